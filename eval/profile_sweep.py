"""Where the quick sweep spends its time: a fresh run (world rendering and SIFT included), then the
same sweep again with features and the world cached but every unit recomputed (--force).

    python eval/profile_sweep.py [--config configs/quick.yaml] [--out /tmp/profile_quick]

Prints each stage's seconds and share; the stages are the sweep's own timers (manifest.json).
"""

from __future__ import annotations

import argparse
import shutil
import time
from pathlib import Path

from ssavlad_torch.evaluation.sweep import run_sweep
from ssavlad_torch.evaluation.sweep_config import load_sweep_config


def show(title: str, manifest: dict, wall: float) -> None:
    t = manifest["timings_s"]
    total = manifest["total_s"]
    print(f"\n{title}: {total:.1f} s in run_sweep ({wall:.1f} s wall incl. imports)")
    for k, v in sorted(t.items(), key=lambda kv: -kv[1]):
        print(f"  {k:26s} {v:7.2f} s  {100 * v / total:5.1f}%")
    inherent = sum(v for k, v in t.items() if k.startswith(("features", "dataset")))
    print(f"  {'outside SIFT + rendering':26s} {total - inherent:7.2f} s  "
          f"{100 * (total - inherent) / total:5.1f}%")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--config", default="configs/quick.yaml")
    ap.add_argument("--out", default="/tmp/profile_quick")
    args = ap.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    cfg = load_sweep_config(args.config)
    t = time.perf_counter()
    show("fresh (renders the world, extracts SIFT)", run_sweep(cfg, out, progress=False),
         time.perf_counter() - t)
    t = time.perf_counter()
    show("features cached, every unit recomputed", run_sweep(cfg, out, progress=False, force=True),
         time.perf_counter() - t)


if __name__ == "__main__":
    main()
