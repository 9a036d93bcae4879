"""Score MRCLAM filter configs on part of a dataset, all in one batched filter run: the
out-of-sample check of ``ssavlad mrclam tune --time-fraction`` / ``--robots``.

    python -m eval.mrclam_holdout ../shared/data/mrclam/Dataset6 --time-fraction 0.5,1 \\
        default tuned_first_half.yaml

Each config is a YAML for ``--config`` (``default``: the built-in defaults). Prints per config the
gated innovation NLL per sighting and the range-bearing EKF's position RMSE (m) on the part given
(the filter of ``ssavlad mrclam``'s ``ekf_range_bearing``). Configs that differ only in the
tuner's noise parameters (``PARAMETERS``) share one batched run; each group of configs that differ
elsewhere (grid, gate, ``range_bearing.update``, ...) gets its own.
"""

from __future__ import annotations

import argparse

from ssavlad_torch.config import load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_tune import PARAMETERS, evaluate_settings, subset_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir")
    p.add_argument("configs", nargs="+", help="YAML configs, or 'default'")
    p.add_argument("--robots", default=None, help="comma-separated robot names (default: all)")
    p.add_argument("--time-fraction", default="0,1",
                   help="A,B: the part of each run in time (default: 0,1)")
    a = p.parse_args()
    cfgs = [MrclamConfig() if c == "default" else load_config(MrclamConfig, c) for c in a.configs]
    frac = tuple(float(v) for v in a.time_fraction.split(","))
    robots = a.robots.split(",") if a.robots else None
    ds = subset_dataset(load_mrclam(a.dataset_dir), robots, frac)
    settings = [{k: getattr(getattr(c, sec), keys[0]) for k, (sec, keys) in PARAMETERS.items()} for c in cfgs]
    groups: dict[str, list[int]] = {}
    for i, c in enumerate(cfgs):
        groups.setdefault(repr(_rest(c)), []).append(i)
    scores: dict[int, tuple[float, float]] = {}
    for idx in groups.values():
        sc = evaluate_settings(prepare_mrclam(ds, cfgs[idx[0]]), [settings[i] for i in idx])
        scores.update(zip(idx, zip(sc["nll"].tolist(), sc["rmse"].tolist())))
    print(f"{ds.name}: robots {', '.join(r.name for r in ds.robots)}")
    for i, (name, s) in enumerate(zip(a.configs, settings)):
        vals = ", ".join(f"{k}={v:.4g}" for k, v in s.items())
        rb = cfgs[i].range_bearing
        print(f"{name}: nll {scores[i][0]:.4f}  rmse {scores[i][1]:.5f} m  ({vals}; update {rb.update}, "
              f"huber_k {rb.huber_k:.4g}, iterations {rb.update_iterations}, gate {rb.gate})")


def _rest(cfg: MrclamConfig) -> dict:
    """The config without the tuner's noise parameters: what one batched run must share."""
    d = cfg.to_dict()
    for sec, keys in PARAMETERS.values():
        for k in keys:
            d[sec].pop(k, None)
    return d


if __name__ == "__main__":
    main()
