"""The evaluation sweep on a tiny config: every output file, the results schema, resume, configs."""

from __future__ import annotations

import json
import math
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from corridor_subset import small_corridor

from ssavlad_torch.cli import main as cli_main
from ssavlad_torch.config import apply_overrides
from ssavlad_torch.evaluation.results import COLUMNS, Row, read_rows, write_rows
from ssavlad_torch.evaluation.sweep import SCENARIOS
from ssavlad_torch.evaluation.sweep_config import load_sweep_config, sweep_config_from_dict

REPO = Path(__file__).resolve().parents[1]

TINY_WORLD = {
    "name": "tiny",
    "seed": 3,
    "floorplan": {"size": [8.0, 5.0], "walls": [{"start": [4, 0], "end": [4, 5], "doors": [[2.5, 1.2]]}]},
    "textures": {"texels_per_m": 60},
    "posters": {"count": 3},
    "camera": {"width": 160, "height": 120},
    "robot": {"camera_rate_hz": 2.0,
              "odometry_noise": {"k_s": 5e-4, "k_s_theta": 2e-4, "k_theta_theta": 1e-3}},
    "route": [[1.0, 2.5], [3.0, 2.5], [5.5, 2.5], [6.5, 3.8], [6.5, 1.2], [5.5, 2.5], [1.5, 2.5]],
    "queries": [{"gain": 0.8, "gamma": 1.1, "noise_std": 0.02, "blur_sigma": 0.8, "lateral_offset": 0.2}],
    "calibration": [{"gain": 0.9, "noise_std": 0.02, "blur_sigma": 0.8, "lateral_offset": -0.15}],
    "train": {"count": 10},
    "wsn": {"spacing": 3.0},
}


@pytest.fixture(scope="module")
def tiny_sweep(tmp_path_factory) -> tuple[Path, Path, dict]:
    root = tmp_path_factory.mktemp("sweep")
    (root / "world.yaml").write_text(yaml.safe_dump(TINY_WORLD))
    cfg = {
        "name": "tiny",
        "datasets": [{"name": "tiny", "kind": "world", "config": "world.yaml"}],
        "ks": [8, 16],
        "pca_dims": [4],
        "sigma_scales": [0.25, 1.0],
        "seeds": [0, 1],
        "cache_dir": "cache",  # relative: resolves against the config file's folder
        "filter": {"dt": 0.2, "wsn": {"bias": {"share": 0.5, "tau": 8.0}}},  # with the WSN bias state
    }
    (root / "sweep.yaml").write_text(yaml.safe_dump(cfg))
    out = root / "run"
    assert cli_main(["eval", "--config", str(root / "sweep.yaml"), "--out", str(out), "--no-progress"]) == 0
    return root, out, cfg


def test_sweep_writes_every_output(tiny_sweep) -> None:
    _, out, _ = tiny_sweep
    for name in ("results.csv", "table1.md", "manifest.json", "fig1.png", "fig2.png", "fig3.png", "fig4.png",
                 "cdf_position.png", "sigma_position.png", "sigma_recall.png"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    for png in out.glob("*.png"):
        assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    m = json.loads((out / "manifest.json").read_text())
    assert {"config", "seeds", "versions", "git_revision", "timings_s", "total_s", "units",
            "outputs"} <= set(m)
    assert m["versions"]["torch"] and m["config"]["name"] == "tiny" and m["seeds"] == [0, 1]
    assert m["units"] == {"done": 5, "resumed": 0}  # baselines + 2 K x 2 seeds
    wsn = next(iter(m["calibration"].values()))["wsn"]  # the WSN covariance the filter used, and from what
    assert "calibrated" in wsn["source"] and wsn["tau_samples"] >= 1 and len(wsn["cov"]) == 2
    bm = wsn["bias_model"]  # a share of the calibrated error variance, in the state
    c0 = (wsn["cov"][0][0] + wsn["cov"][1][1]) / 2
    assert bm["tau"] == 8.0 and math.isclose(bm["sigma"] ** 2, 0.5 * c0) and bm["white_share"] == 1.0
    lm = next(iter(m["calibration"].values()))["landmarks"]  # Eq. 20, noise calibrated on the world's
    assert lm["model"] == "pose" and "calibrated" in lm["sigma_range_source"]
    for key, world in (("sigma_range", 0.05), ("sigma_bearing", 0.02), ("sigma_rel_theta", 0.05)):
        assert world / 2 < lm[key] < 2 * world, (key, lm[key])  # the sim's SightingConfig defaults
    t1 = (out / "table1.md").read_text()
    for label in ("odometry-only", "WSN-only", "VLAD (vision only)", "SSA-VLAD-R (vision + WSN)",
                  "robustness", "dead reckoning"):
        assert label in t1, label


def test_results_are_tidy_and_complete(tiny_sweep) -> None:
    _, out, _ = tiny_sweep
    header = (out / "results.csv").read_text().splitlines()[0]
    assert header.split(",") == COLUMNS
    rows = read_rows(out / "results.csv")
    keys = {(r.dataset, r.method, r.scenario, r.K, r.dim, None if math.isnan(r.sigma) else r.sigma, r.seed,
             r.metric)
            for r in rows}
    assert len(keys) == len(rows), "one row per dataset x method x scenario x K x dim x sigma x seed x metric"
    methods = {r.method for r in rows}
    assert methods == {"VLAD", "RNN-VLAD", "SSA-VLAD", "odometry-only", "WSN-only", "dead-reckoning"}
    scenarios = {r.scenario for r in rows}
    assert scenarios == set(SCENARIOS) | {"retrieval", "-"}
    for K in (8, 16):
        for seed in (0, 1):
            for dim in (K * 128, 4):
                for m, s in (("VLAD", None), ("RNN-VLAD", None), ("SSA-VLAD", 0.25), ("SSA-VLAD", 1.0)):
                    for sc in SCENARIOS:
                        for metric in ("pos_mean", "head_rmse"):
                            assert ("tiny", m, sc, K, dim, s, seed, metric) in keys, \
                                (m, sc, K, dim, s, seed, metric)
                    assert ("tiny", m, "retrieval", K, dim, s, seed, "recall@1_2m") in keys
    pos = [r.value for r in rows if r.metric == "pos_mean"]
    assert all(np.isfinite(pos)) and all(v >= 0 for v in pos)
    rec = [r.value for r in rows if r.metric.startswith("recall@")]
    assert all(0 <= v <= 1 for v in rec)
    dr = [r.value for r in rows if r.method == "dead-reckoning" and r.metric == "pos_mean"]
    fused = [r.value for r in rows if r.scenario == "fused" and r.metric == "pos_mean"]
    assert min(dr) > 0 and np.mean(fused) < 5.0  # the filter is not lost in a 8 m x 5 m world
    head = [r.value for r in rows if r.metric == "head_rmse"]  # radians, |wrapped difference|
    assert (all(0 <= v <= math.pi for v in head)
            and {r.method for r in rows if r.metric == "head_rmse"} == methods)


def test_interrupted_sweep_resumes(tiny_sweep) -> None:
    root, out, _ = tiny_sweep
    before = read_rows(out / "results.csv")
    part = sorted((out / "parts" / "tiny").glob("K16_seed1_*.csv"))[0]
    part.unlink()  # as if the run had been killed before this unit finished
    assert cli_main(["eval", "--config", str(root / "sweep.yaml"), "--out", str(out), "--no-progress"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["units"] == {"done": 1, "resumed": 4}
    after = read_rows(out / "results.csv")
    # the recomputed unit ran alone in its filter batch: the same numbers up to float rounding
    key = lambda r: (r.dataset, r.method, r.scenario, r.K, r.dim, str(r.sigma), r.seed, r.metric)  # noqa: E731
    assert [key(r) for r in after] == [key(r) for r in before]
    np.testing.assert_allclose([r.value for r in after], [r.value for r in before], rtol=1e-12, atol=1e-14)
    assert not list(out.rglob("*.tmp")), "no temporary files left behind"


def test_changed_config_does_not_reuse_stale_parts(tiny_sweep, tmp_path: Path) -> None:
    root, out, cfg = tiny_sweep
    changed = dict(cfg, retrieval={"k": 3})
    p = root / "changed.yaml"  # beside the world config its relative path names
    p.write_text(yaml.safe_dump(changed))
    copy = tmp_path / "run"  # a copy of the finished run: the other tests read the original
    shutil.copytree(out, copy)
    # another config into the same folder is refused (issue 12), nothing recomputed ...
    assert cli_main(["eval", "--config", str(p), "--out", str(copy), "--no-progress"]) == 2
    # ... unless forced; then an earlier run's output this run does not write is removed
    m = json.loads((copy / "manifest.json").read_text())
    (copy / "cdf_old.png").write_bytes(b"old figure")
    (copy / "manifest.json").write_text(json.dumps(dict(m, outputs=m["outputs"] + ["cdf_old.png"])))
    assert cli_main(["eval", "--config", str(p), "--out", str(copy), "--no-progress", "--force"]) == 0
    m = json.loads((copy / "manifest.json").read_text())
    assert m["units"]["done"] == 5 and m["units"]["resumed"] == 0
    assert not (copy / "cdf_old.png").exists()
    assert not (copy / ".lock").exists()


def test_corridor_sweep_rows(corridor_dir: Path, tmp_path: Path) -> None:
    cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(corridor_dir)}],
           "ks": [16], "sigma_scales": [0.25], "seeds": [0],
           "codebook": {"train_on": ["db", "query"], "transductive": True},
           "cache_dir": str(tmp_path / "cache")}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert cli_main(["eval", "--config", str(p), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    rows = read_rows(tmp_path / "run" / "results.csv")
    r1 = {r.method: r.value for r in rows if r.metric == "recall@1"}
    assert set(r1) == {"VLAD", "RNN-VLAD", "SSA-VLAD"} and all(0.2 < v < 0.9 for v in r1.values())
    assert "corridor: retrieval" in (tmp_path / "run" / "table1.md").read_text()


def test_config_errors_name_the_key(tmp_path: Path) -> None:
    base = {"name": "x", "datasets": [{"name": "w", "kind": "world", "config": "w.yaml"}]}
    with pytest.raises(ValueError, match=r"kss: unknown key; allowed in the top level"):
        sweep_config_from_dict({**base, "kss": [1]})
    with pytest.raises(ValueError, match=r"filter.dtt: unknown key; allowed in filter"):
        sweep_config_from_dict({**base, "filter": {"dtt": 1}})
    with pytest.raises(ValueError, match="filter.wsn.window: expected a number, got 'abc'"):
        sweep_config_from_dict({**base, "filter": {"wsn": {"window": "abc"}}})
    with pytest.raises(ValueError, match=r"datasets.0.kind: expected one of \['world'"):
        sweep_config_from_dict({**base, "datasets": [{"name": "w", "kind": "wrld", "config": "w.yaml"}]})
    with pytest.raises(ValueError, match="needs 'config'"):
        sweep_config_from_dict({"name": "x", "datasets": [{"name": "w", "kind": "world"}]})
    with pytest.raises(ValueError, match="methods: unknown"):
        sweep_config_from_dict({**base, "methods": ["NetVLAD"]})
    with pytest.raises(ValueError, match="ks: the list is empty"):
        sweep_config_from_dict({**base, "ks": []})
    with pytest.raises(ValueError, match="filter.wsn.bias: tau: expected a positive number"):
        sweep_config_from_dict({**base, "filter": {"wsn": {"bias": {"share": 0.5, "tau": 0}}}})
    with pytest.warns(DeprecationWarning, match="sigma_scales"):
        assert sweep_config_from_dict({**base, "sigmas": [0.5]}).sigma_scales == [0.5]
    for name in ("quick", "paper", "corridor", "mrclam", "fusion_worlds"):
        load_sweep_config(REPO / "configs" / f"{name}.yaml")  # the shipped configs parse


def test_config_paths_resolve_against_the_config_folder(tmp_path: Path) -> None:
    cfg = load_sweep_config(REPO / "configs" / "quick.yaml")
    assert Path(cfg.datasets[0].config) == REPO / "configs" / "world_small.yaml"
    cfg = load_sweep_config(REPO / "configs" / "corridor.yaml")
    assert Path(cfg.datasets[0].path).resolve() == (REPO.parent / "shared" / "data" / "corridor").resolve()


def test_paths_set_on_the_command_line_resolve_against_the_current_folder(tmp_path: Path,
                                                                          monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    cfg = load_sweep_config(REPO / "configs" / "corridor.yaml",
                            overrides=["datasets.0.path=data/c", "cache_dir=c"])
    assert Path(cfg.datasets[0].path) == tmp_path / "data" / "c" and Path(cfg.cache_dir) == tmp_path / "c"
    cfg = load_sweep_config(REPO / "configs" / "quick.yaml", overrides=["seeds=[0]"])  # the file's own paths
    assert Path(cfg.datasets[0].config) == REPO / "configs" / "world_small.yaml"


def test_wrong_typed_value_is_rejected_before_any_work(tmp_path: Path, capsys) -> None:
    """A wrong-typed value names its key in one line, and nothing (world, features) is computed."""
    out = tmp_path / "run"
    rc = cli_main(["eval", "--config", str(REPO / "configs" / "quick.yaml"), "--out", str(out),
                   "--set", "filter.wsn.window=abc"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1, err
    assert "quick.yaml: filter.wsn.window: expected a number, got 'abc'" in err[0]
    assert not out.exists(), "nothing may be written before the config is valid"


def test_config_overrides() -> None:
    base = {"name": "x", "filter": {"dt": 0.1}, "ks": [16], "datasets": [{"name": "a", "path": "p"}]}
    out = apply_overrides(base, ["filter.wsn.bias.share=1.0", "ks=[8, 16]", "report.table_k=8", "name=y",
                                 "filter.wsn.sigma=null", "datasets.0.path=/data/q"])
    assert out == {"name": "y", "filter": {"dt": 0.1, "wsn": {"bias": {"share": 1.0}, "sigma": None}},
                   "ks": [8, 16], "report": {"table_k": 8}, "datasets": [{"name": "a", "path": "/data/q"}]}
    assert base["filter"] == {"dt": 0.1} and base["datasets"][0]["path"] == "p"  # the input is not changed
    with pytest.raises(ValueError, match="expected KEY=VALUE"):
        apply_overrides(base, ["filter.dt"])
    with pytest.raises(ValueError, match="ks.a: no list item 'a'"):
        apply_overrides(base, ["ks.a=1"])
    with pytest.raises(ValueError, match="datasets.3: no list item"):
        apply_overrides(base, ["datasets.3.path=x"])
    cfg = load_sweep_config(REPO / "configs" / "quick.yaml", overrides=["filter.wsn.window=3", "seeds=[0]"])
    assert cfg.filter.wsn.window == 3 and cfg.seeds == [0]
    with pytest.raises(ValueError, match=r"filter.wsn.windw: unknown key"):
        load_sweep_config(REPO / "configs" / "quick.yaml", overrides=["filter.wsn.windw=3"])


def test_table1_cells_are_recomputed_from_results_csv(tiny_sweep) -> None:
    """Every Table 1 cell equals the seed mean ± sd (ddof 1) of its results.csv rows."""
    _, out, _ = tiny_sweep
    rows = read_rows(out / "results.csv")
    lines = [ln for ln in (out / "table1.md").read_text().splitlines() if ln.startswith("| ")][1:]
    table = {ln.split(" | ")[0][2:]: [c.strip(" |") for c in ln.split(" | ")[1:]] for ln in lines[:8]}
    metrics = ("pos_std", "feat_std", "pos_mean", "pos_rmse", "pos_max", "feat_mean")
    K, dim, sig = 16, 16 * 128, 0.25
    for label, method, scenario in [("odometry-only", "odometry-only", "-"), ("WSN-only", "WSN-only", "-"),
                                    ("VLAD (vision only)", "VLAD", "vision-only"),
                                    ("SSA-VLAD-R (vision + WSN)", "SSA-VLAD", "fused")]:
        for metric, cell in zip(metrics, table[label]):
            v = [r.value for r in rows if r.method == method and r.scenario == scenario and r.metric == metric
                 and (scenario == "-" or (r.K == K and r.dim == dim))
                 and (method != "SSA-VLAD" or r.sigma == sig)]
            assert len(v) == 2, (label, metric)
            assert cell == f"{100 * np.mean(v):.1f} ± {100 * np.std(v, ddof=1):.1f}", (label, metric, cell, v)


def test_results_csv_stats_match_the_saved_errors(tiny_sweep) -> None:
    """results.csv's mean / std / max of the position error are those of the saved per-step errors."""
    _, out, _ = tiny_sweep
    rows = read_rows(out / "results.csv")
    value = {(r.method, r.scenario, r.K, r.dim, None if math.isnan(r.sigma) else r.sigma, r.seed,
              r.metric): r.value
             for r in rows}
    checked = 0
    for sdir in (out / "parts" / "tiny").glob("*.samples"):
        labels = json.loads((sdir / "index.json").read_text())
        for i, label in enumerate(labels):
            e = np.load(sdir / f"{i}.npy").astype(np.float64)
            if label.startswith("feat:"):  # feature errors, one per landmark (bootstrap intervals)
                continue
            if "|" in label:  # "<variant label>|<scenario>|K<K>|seed<seed>": fused / vision-only, full dim
                vlabel, scenario, k, sd = label.split("|")
                K, seed = int(k[1:]), int(sd[4:])
                sigma = float(vlabel.split("sigma ")[1].rstrip("x)")) if "sigma" in vlabel else None
                key = (vlabel.split(" ")[0], scenario, K, K * 128, sigma, seed)
            else:  # a baseline: the same numbers for every seed
                key = (label, "-", 0, 0, None, 0)
            for metric, ref in (("pos_mean", e.mean()), ("pos_std", e.std(ddof=1)), ("pos_max", e.max()),
                                ("pos_n", float(e.size))):
                np.testing.assert_allclose(value[(*key, metric)], ref, rtol=1e-6, err_msg=f"{label} {metric}")
            checked += 1
    assert checked >= 4 * 4 + 3  # (K, seed) units x variants, and the baselines


def test_sweep_vectors_equal_the_encoder_modules(tmp_path: Path) -> None:
    """The sweep's multi-variant encoding and PCA give each public nn.Module's vectors, for every
    method, K, sigma scale and PCA dimension."""
    from ssavlad_torch.codebook import train_codebook
    from ssavlad_torch.encoders import build_encoder, encoder_options
    from ssavlad_torch.evaluation.kind_world_vision import variants
    from ssavlad_torch.evaluation.sweep_config import EncoderSpec
    from ssavlad_torch.evaluation.vision import ImageSet, encode_variants, project_pca, variant_encoders
    from ssavlad_torch.features import FeatureSet, SIFTConfig

    gen = np.random.default_rng(0)
    descs = [gen.random((n, 128), dtype=np.float32) * 0.2 for n in (40, 7, 0, 25, 60, 33, 12, 50)]
    fs = FeatureSet(paths=[f"{i}.png" for i in range(len(descs))], descriptors=descs, config=SIFTConfig())
    frames = type("F", (), {"__len__": lambda self: len(descs), "traversal": ["train"] * len(descs)})()
    sets = {"a": ImageSet("a", frames, fs)}
    cfg = sweep_config_from_dict({"name": "v",
                                  "datasets": [{"name": "w", "kind": "world", "config": "w.yaml"}],
                                  "sigma_scales": [0.25, 1.0]})
    spec = EncoderSpec(intra=True)
    x_all, m_all = fs.padded()
    for K in (4, 8):
        cb = train_codebook(np.concatenate([d for d in descs if len(d)]), K, seed=0)
        vs = variants(cfg)
        encs = variant_encoders(cb, vs, spec)
        got = encode_variants(encs, sets, bucket=3)
        for v, enc_sweep, vecs in zip(vs, encs, got):
            opts = encoder_options(v.method, sigma_scale=v.sigma, power=spec.power, intra=spec.intra,
                                   rnn_r=spec.rnn_r, rnn_decay=spec.rnn_decay)
            module = build_encoder(v.method, cb, **opts)
            torch.testing.assert_close(vecs["a"], module(x_all, m_all), rtol=1e-5, atol=1e-6)
            for dim in (2, 5):
                pv = project_pca(enc_sweep, vecs, ["a"], dim)
                module.fit_pca(x_all, m_all, dim)
                torch.testing.assert_close(pv["a"], module(x_all, m_all), rtol=1e-4, atol=1e-5)


def test_results_csv_round_trip_and_errors(tmp_path: Path) -> None:
    rows = [Row("d", "VLAD", "fused", 8, 1024, math.nan, 0, "pos_mean", 0.25),
            Row("d", "SSA-VLAD", "fused", 8, 1024, 0.25, 1, "pos_std", 0.125)]
    write_rows(tmp_path / "r.csv", rows)
    back = read_rows(tmp_path / "r.csv")
    assert back[1] == rows[1] and math.isnan(back[0].sigma) and back[0].value == 0.25
    (tmp_path / "bad.csv").write_text(",".join(COLUMNS) + "\nd,VLAD,fused,eight,1024,,0,pos_mean,0.1\n")
    with pytest.raises(ValueError, match="bad.csv: line 2"):
        read_rows(tmp_path / "bad.csv")


def test_an_interrupt_keeps_the_finished_filter_units(tiny_sweep, monkeypatch) -> None:
    """With one unit per filter batch, a run interrupted in its second filter batch keeps the
    baselines and the first unit on disk, and the re-run resumes them (issue 12)."""
    import ssavlad_torch.evaluation.kind_world as kw

    root, _, cfg = tiny_sweep
    p = root / "one_per_batch.yaml"  # beside the fixture's: the same cached world and features
    p.write_text(yaml.safe_dump(dict(cfg, ks=[8], filter=dict(cfg["filter"], max_batch=1))))
    out = root / "interrupted"
    real, calls = kw.filter_units, []

    def interrupt_second(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt  # as a Ctrl-C during the second batched filter run
        return real(*a, **k)

    monkeypatch.setattr(kw, "filter_units", interrupt_second)
    with pytest.raises(KeyboardInterrupt):
        cli_main(["eval", "--config", str(p), "--out", str(out), "--no-progress"])
    assert not (out / ".lock").exists(), "the lock is released on an interrupt"
    kept = sorted(q.name.split("_")[0] for q in (out / "parts" / "tiny").glob("*.csv"))
    assert kept == ["K8", "baselines"], kept
    monkeypatch.setattr(kw, "filter_units", real)
    assert cli_main(["eval", "--config", str(p), "--out", str(out), "--no-progress"]) == 0
    m = json.loads((out / "manifest.json").read_text())
    assert m["units"] == {"done": 1, "resumed": 2}


def test_map_only_protocol_never_trains_on_queries(corridor_dir: Path, tmp_path: Path, monkeypatch,
                                                   capsys) -> None:
    """The codebook's training descriptors are exactly the map's; the queries' reach it only with
    ``codebook.transductive`` (which shows this test can see a leak), and asking for them without
    it is a one-line config error naming the key."""
    import ssavlad_torch.evaluation.vision as vision
    from ssavlad_torch.features import extract_folder

    root = small_corridor(corridor_dir, tmp_path / "c")
    seen: list[np.ndarray] = []
    real = vision.train_codebook
    monkeypatch.setattr(vision, "train_codebook",
                        lambda x, *a, **kw: (seen.append(x.copy()), real(x, *a, **kw))[1])
    db = {r.tobytes() for r in extract_folder(root / "ref", num_workers=0, progress=False).stack()}
    qu = {r.tobytes() for r in extract_folder(root / "query", num_workers=0, progress=False).stack()}
    assert db and qu and not db & qu

    def run(extra: dict, out: str) -> int:
        cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(root)}],
               "ks": [4], "methods": ["VLAD"], "seeds": [0], "cache_dir": str(tmp_path / out / "cache"),
               **extra}
        p = tmp_path / f"{out}.yaml"
        p.write_text(yaml.safe_dump(cfg))
        return cli_main(["eval", "--config", str(p), "--out", str(tmp_path / out), "--no-progress"])

    assert run({"retrieval": {"rerank_k": 3, "seq_length": 3}}, "map") == 0   # default: the map (db) only
    rows = {r.tobytes() for r in seen[-1]}
    assert rows == db and not rows & qu and len(seen[-1]) == len(db)
    metrics = {r.metric: r.value for r in read_rows(tmp_path / "map" / "results.csv")}
    assert {"recall@1", "recall@1_rerank", "recall@1_seq_causal", "recall@1_seq_lag"} <= set(metrics)
    assert all(0.0 <= metrics[m] <= 1.0 for m in ("recall@1_rerank", "recall@1_seq_causal"))
    assert run({"codebook": {"train_on": ["db", "query"], "transductive": True}}, "trans") == 0
    assert {r.tobytes() for r in seen[-1]} == db | qu            # the named option does reach the queries
    capsys.readouterr()
    assert run({"codebook": {"train_on": ["db", "query"]}}, "leak") == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "codebook.train_on" in err[0] and "transductive" in err[0], err
    assert run({"datasets": [{"name": "corridor", "kind": "corridor", "path": str(root),
                              "train_on": ["query"]}]}, "leak2") == 2
    assert "datasets.0.train_on" in capsys.readouterr().err


def test_corridor_query_without_features_is_a_miss_not_index_0(corridor_dir: Path, tmp_path: Path) -> None:
    import cv2

    root = small_corridor(corridor_dir, tmp_path / "c")
    first = sorted((root / "query").iterdir())[0]
    first.unlink()
    cv2.imwrite(str(first), np.full((120, 160, 3), 128, np.uint8))   # flat: no DoG keypoint
    gt = np.empty((8, 2), dtype=object)
    for i in range(8):
        gt[i] = [i, list(range(8))]   # every answer is right: only "no answer" can be wrong
    np.save(root / "ground_truth_new.npy", gt, allow_pickle=True)
    cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(root)}],
           "ks": [4], "methods": ["VLAD"], "seeds": [0], "cache_dir": str(tmp_path / "cache"),
           "retrieval": {"seq_length": 3}}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert cli_main(["eval", "--config", str(p), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    m = {r.metric: r.value for r in read_rows(tmp_path / "run" / "results.csv")}
    assert m["queries_without_features"] == 1.0
    # any index counts as correct here, so an unguarded search would score the featureless query a hit
    assert m["recall@5"] == m["recall@1"] == m["recall@1_seq_causal"] == 7 / 8


def test_corridor_map_split_rules_report_their_picks(corridor_dir: Path, tmp_path: Path) -> None:
    """``encoder.sigma_rule: map-split`` and ``retrieval.rerank_fusion: map-split``: the picks come
    from the map traversal alone and the headline SSA-VLAD rows repeat the retrieval rows at the pick."""
    from ssavlad_torch.evaluation.map_split import RERANK_WEIGHTS

    root = small_corridor(corridor_dir, tmp_path / "c", n=12)
    cfg = {"name": "c", "datasets": [{"name": "corridor", "kind": "corridor", "path": str(root)}],
           "ks": [4], "methods": ["VLAD", "SSA-VLAD"], "sigma_scales": [0.1, 1.0], "seeds": [0],
           "cache_dir": str(tmp_path / "cache"), "encoder": {"sigma_rule": "map-split"},
           "retrieval": {"rerank_k": 3, "rerank_fusion": "map-split", "rerank_model": "homography",
                         "rerank_threshold": 3.0}}
    p = tmp_path / "c.yaml"
    p.write_text(yaml.safe_dump(cfg))
    assert cli_main(["eval", "--config", str(p), "--out", str(tmp_path / "run"), "--no-progress"]) == 0
    rows = read_rows(tmp_path / "run" / "results.csv")
    split = {r.sigma: r.value for r in rows if r.scenario == "map-split" and r.metric == "recall@1"}
    assert set(split) == {0.1, 1.0} and all(0.0 <= v <= 1.0 for v in split.values())
    (pick,) = [r.value for r in rows if r.metric == "sigma_map_split_factor"]
    assert pick in split
    head = {r.metric: r.value for r in rows if r.scenario == "retrieval-sigma-map"}
    same = {r.metric: r.value for r in rows if r.scenario == "retrieval" and r.method == "SSA-VLAD"
            and r.sigma == pick}
    assert head == same and "recall@1_rerank_inliers" in head
    ws = {r.value for r in rows if r.metric == "rerank_map_split_factor"}
    assert ws and ws <= set(RERANK_WEIGHTS)
    assert "| SSA-VLAD (sigma by the map split: " in (tmp_path / "run" / "table1.md").read_text()
    assert (tmp_path / "run" / "recall_at_n_corridor.png").stat().st_size > 0     # the report's figures
    assert (tmp_path / "run" / "strip_corridor.png").stat().st_size > 0
