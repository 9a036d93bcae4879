"""The working tree's encoders against a git revision's, and both against the per-image baseline.

    python eval/bench_encode_ab.py --rev REV [--k 64] [--threads 1] [--rounds 15] [--compile]
                                   [--real DIR] [--sparse-cap E]

The package of ``REV`` (``git archive``) is imported under another name beside the working tree's,
on the data of ``bench_encode.py`` (synthetic SIFT-like B = 64, N = 1000, or ``--real DIR``). Each
round runs the numpy + faiss baseline of ``bench_encode.py`` once, then every encoder of both trees
once (VLAD, RNN-VLAD, SSA-VLAD; ``--compile`` adds SSA-VLAD under whole-graph ``torch.compile``
and the tree's regional ``compile_weights=True``); the best of
``--rounds`` rounds is kept. Interleaving gives the old code, the new code and the baseline the
same machine load, which is what makes these ratios usable on a shared machine. One thread is
timed by process CPU time, more by wall time. ``--sparse-cap E`` sets the working tree's chunk cap
for encodings without SSA-VLAD (``SPARSE_MAX_ELEMS``, VLAD and RNN-VLAD) to 2^E entries.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import subprocess
import sys
import tarfile
import tempfile
import time
from pathlib import Path

import torch

try:
    from bench_encode import baseline_vlad, load_real, synthetic  # run as a script
except ImportError:
    from eval.bench_encode import baseline_vlad, load_real, synthetic  # python -m eval.bench_encode_ab

import ssavlad_torch.codebook as new_codebook
import ssavlad_torch.encoders as new_encoders

ROOT = Path(__file__).resolve().parents[1]


def import_revision(rev: str, into: Path):
    """(codebook, encoders) modules of ``rev``'s package, imported as ``ssavlad_rev``."""
    tar = subprocess.run(["git", "-C", str(ROOT), "archive", rev, "ssavlad_torch"], capture_output=True,
                         check=True).stdout
    with tarfile.open(fileobj=io.BytesIO(tar)) as t:
        t.extractall(into, filter="data")
    shutil.move(into / "ssavlad_torch", into / "ssavlad_rev")
    sys.path.insert(0, str(into))
    import ssavlad_rev.codebook as cb
    import ssavlad_rev.encoders as enc

    return cb, enc


def main() -> None:
    import faiss

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rev", default="HEAD", help="the git revision to compare with (default HEAD)")
    ap.add_argument("--k", type=int, default=64)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--rounds", type=int, default=15)
    ap.add_argument("--compile", action="store_true")
    ap.add_argument("--real", type=Path, default=None)
    ap.add_argument("--sparse-cap", type=int, default=None, help="the tree's SPARSE_MAX_ELEMS as 2^E")
    args = ap.parse_args()
    if args.sparse_cap is not None:
        import ssavlad_torch.encoders.aggregation as agg

        agg.SPARSE_MAX_ELEMS = 1 << args.sparse_cap
    torch.set_num_threads(args.threads)
    faiss.omp_set_num_threads(args.threads)
    tmp = Path(tempfile.mkdtemp())
    old_codebook, old_encoders = import_revision(args.rev, tmp)
    g = torch.Generator().manual_seed(0)
    if args.real is not None:
        train, x, mask = load_real(args.real)
        cb = new_codebook.train_codebook(train, args.k, seed=0)
    else:
        x = synthetic(64, 1000, 128, g)
        mask, train = torch.ones(64, 1000, dtype=torch.bool), x.reshape(-1, 128)
        cb = new_codebook.Codebook(train[torch.randperm(train.shape[0], generator=g)[: args.k]].clone()
                                   ).fit_stats(train[:20000])
    old_cb = old_codebook.Codebook(cb.centers.clone(), cb.radii.clone(), stats=dict(cb.stats))
    xn, cn = [x[b][mask[b]].numpy() for b in range(x.shape[0])], cb.centers.numpy()
    index = faiss.IndexFlatL2(cn.shape[1])
    index.add(cn)
    fns = {"baseline": lambda: [baseline_vlad(v, cn, index) for v in xn]}
    for name in ("VLAD", "RNNVLAD", "SSAVLAD"):
        for tag, mod, book in ((args.rev, old_encoders, old_cb), ("tree", new_encoders, cb)):
            fns[f"{name} {tag}"] = (lambda e: lambda: e(x, mask))(getattr(mod, name)(book))
    if args.compile:
        for tag, mod, book in ((args.rev, old_encoders, old_cb), ("tree", new_encoders, cb)):
            enc = torch.compile(mod.SSAVLAD(book, check_inputs=False), fullgraph=True)
            fns[f"SSAVLAD compiled {tag}"] = (lambda e: lambda: e(x, mask))(enc)
        regional = new_encoders.SSAVLAD(cb, compile_weights=True)  # the weight passes compiled
        fns["SSAVLAD regional tree"] = lambda: regional(x, mask)
    clock = time.process_time if args.threads == 1 else time.perf_counter
    best = dict.fromkeys(fns, float("inf"))
    with torch.inference_mode():
        for f in fns.values():
            f()
        for _ in range(args.rounds):
            for k, f in fns.items():
                t = clock()
                f()
                best[k] = min(best[k], clock() - t)
    shutil.rmtree(tmp, ignore_errors=True)
    print(f"threads={args.threads} K={args.k} {args.real or 'synthetic'}; best of {args.rounds} rounds "
          f"({'cpu' if args.threads == 1 else 'wall'} time); load average {os.getloadavg()[0]:.1f}")
    for k, v in best.items():
        print(f"  {k:28s} {x.shape[0] / v:7.0f} img/s  {best['baseline'] / v:5.2f}x baseline")


if __name__ == "__main__":
    main()
