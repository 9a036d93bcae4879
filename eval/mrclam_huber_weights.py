"""How much the Huber update down-weights on MRCLAM (a diagnosis; nothing is chosen by it).

    python -m eval.mrclam_huber_weights ../shared/data/mrclam/Dataset6 --time-fraction 0,0.5

Runs ``ekf_range_bearing`` with ``configs/mrclam_update_huber.yaml`` (or ``--config``) and records,
at every update, each present component's innovation in units of its own std at the prior,
``|y_j| / sqrt(S_jj)``; prints, over the sightings the gate lets in, the share above ``huber_k``,
the median and the mean first-iteration weight ``min(1, k / |e|)`` for range and bearing.
"""

from __future__ import annotations

import argparse

import torch

from ssavlad_torch.config import load_config
from ssavlad_torch.datasets.mrclam import load_mrclam
from ssavlad_torch.ekf.gating import chi2_quantile
from ssavlad_torch.evaluation.mrclam import MrclamConfig, prepare_mrclam
from ssavlad_torch.evaluation.mrclam_tune import evaluate_settings, subset_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("dataset_dir")
    p.add_argument("--config", default="configs/mrclam_update_huber.yaml")
    p.add_argument("--time-fraction", default="0,1")
    a = p.parse_args()
    from ssavlad_torch.ekf import robust  # after --help: the module is newer than some installs

    cfg = load_config(MrclamConfig, a.config)
    rec: list[tuple[torch.Tensor, torch.Tensor]] = []
    inner = robust.update

    def recording(model, aux, x, P, z, R, pres, method):  # the filter calls robust.update by module
        out = inner(model, aux, x, P, z, R, pres, method)
        y, nis, S = out[2], out[3], out[5]
        act = ~torch.isnan(z).any(-1)
        rec.append(((y.abs() / torch.diagonal(S, dim1=1, dim2=2).sqrt())[act], nis[act]))
        return out

    robust.update = recording
    frac = tuple(float(v) for v in a.time_fraction.split(","))
    ds = subset_dataset(load_mrclam(a.dataset_dir), None, frac)
    rmse = float(evaluate_settings(prepare_mrclam(ds, cfg), [{}])["rmse"][0])
    robust.update = inner
    e, nis = torch.cat([r[0] for r in rec]), torch.cat([r[1] for r in rec])
    gate = cfg.range_bearing.gate
    ok = nis <= (chi2_quantile(gate, 2) if gate is not None else float("inf"))
    k = cfg.range_bearing.huber_k
    print(f"{ds.name}: rmse {rmse:.5f} m; sightings {len(nis)}, gated in {int(ok.sum())}")
    for j, name in enumerate(("range", "bearing")):
        ej = e[ok, j]
        print(f"{name}: share |e| > {k}: {float((ej > k).double().mean()):.4f}, median |e| "
              f"{float(ej.median()):.3f}, mean weight {float(torch.clamp(k / ej, max=1.0).mean()):.4f}")


if __name__ == "__main__":
    main()
