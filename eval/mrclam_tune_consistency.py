"""Does ``ssavlad mrclam tune`` find the likelihood's maximum, and is that maximum the truth? On
simulated runs of known noise (``ssavlad_torch.sim.mrclam_like``):

    python -m eval.mrclam_tune_consistency --robots 16 --seeds 0,1,2,3 --rounds 10
    python -m eval.mrclam_tune_consistency --robots 64 --seeds 10,11 --no-search

Per seed it prints fitted / true for the six parameters of
:data:`~ssavlad_torch.evaluation.mrclam_tune.PARAMETERS`, (a) for the tuner's search from a start
2x off and (b) for a reference maximiser of the same objective (L-BFGS-B over the log parameters,
gradients by central differences, 2 p + 1 settings in one batched run; scipy, which comes with
filterpy), and the NLL per sighting of each and of the truth. (a) != (b): the search has not
converged; (b) away from 1 on large runs: the objective is biased; (b) scattering around 1 by seed,
less on more robots: sampling error.
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_tune import apply_values, evaluate_settings, tune_mrclam
from ssavlad_torch.sim.mrclam_like import simulate_mrclam

# The values of tests/test_mrclam_tune.py's recovery test: motion noise large enough to show between
# sightings (every 0.5 s).
TRUTH = {"k_xy": 1e-2, "k_s_theta": 1e-2, "k_theta_theta": 5e-3, "sigma_range": 0.02,
         "sigma_range_per_m": 0.01, "sigma_bearing": 0.01}


def _cfg(values: dict[str, float]) -> MrclamConfig:
    """The filter with the simulation's own noise model: Eq. 19 and these values, no alphas, the
    gate the recovery figures were measured with (chi-square 0.99999)."""
    cfg = apply_values(MrclamConfig(), {**{f"alpha{i}": 0.0 for i in range(1, 5)}, **values})
    return dataclasses.replace(cfg, grid=dataclasses.replace(cfg.grid, dt=0.1),
                               range_bearing=dataclasses.replace(cfg.range_bearing, gate=0.99999),
                               reacquire=dataclasses.replace(cfg.reacquire, enabled=False))


def reference_maximum(setup, start: dict[str, float], h: float = 1e-3) -> tuple[dict[str, float], float]:
    """The NLL's minimiser by L-BFGS-B in log space, batched central-difference gradients."""
    from scipy.optimize import minimize

    names = list(start)
    p = len(names)

    def fun(x: np.ndarray) -> tuple[float, np.ndarray]:
        pts = [x] + [x + h * e for e in np.eye(p)] + [x - h * e for e in np.eye(p)]
        s = evaluate_settings(setup, [dict(zip(names, np.exp(q).tolist())) for q in pts])["nll"].numpy()
        return float(s[0]), (s[1:1 + p] - s[1 + p:]) / (2 * h)

    r = minimize(fun, np.log([start[k] for k in names]), jac=True, method="L-BFGS-B",
                 options={"maxiter": 100, "gtol": 1e-9, "ftol": 1e-13})
    return dict(zip(names, np.exp(r.x).tolist())), float(r.fun)


def _row(label: str, values: dict[str, float], nll: float) -> str:
    return f"  {label:10s} " + " ".join(f"{values[k] / TRUTH[k]:6.3f}" for k in TRUTH) + f"   nll {nll:.6f}"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=16)
    p.add_argument("--steps", type=int, default=1200, help="grid steps of 0.1 s per robot (default 1200)")
    p.add_argument("--seeds", default="0,1,2,3")
    p.add_argument("--rounds", type=int, default=10, help="the search's rounds (default 10)")
    p.add_argument("--no-search", action="store_true", help="only the reference maximum")
    a = p.parse_args()
    start = {k: v * (2.0 if i % 2 else 0.5) for i, (k, v) in enumerate(TRUTH.items())}
    print("fitted / true:", " ".join(TRUTH))
    for seed in (int(s) for s in a.seeds.split(",")):
        ds = simulate_mrclam(TRUTH, robots=a.robots, steps=a.steps, every=5, seed=seed)
        setup = prepare_mrclam(ds, _cfg(start))
        n = sum(len(r.sightings) for r in ds.robots)
        truth = float(evaluate_settings(setup, [TRUTH])["nll"][0])
        print(f"seed {seed}: {a.robots} robots, {n} sightings; truth nll {truth:.6f}")
        if not a.no_search:
            t0 = time.perf_counter()
            res = tune_mrclam(ds, _cfg(start), rounds=a.rounds)
            print(_row(f"search {a.rounds}", res.values, res.score), f"({time.perf_counter() - t0:.0f} s)")
        t0 = time.perf_counter()
        ref, nll = reference_maximum(setup, TRUTH)
        print(_row("reference", ref, nll), f"({time.perf_counter() - t0:.0f} s; truth - maximum "
                                            f"{(truth - nll) * n:.2f} in log-likelihood)", flush=True)


if __name__ == "__main__":
    main()
