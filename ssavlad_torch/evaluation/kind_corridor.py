"""Sweep, kind ``corridor``: real images without poses (Corridor, via VPR-Bench). One unit per
(K, seed): a codebook, every method and sigma encoded through the public encoders, retrieval of
each query against the database traversal: recall@1/@5 against the frame correspondences, and the
frame error of the top match. No filter rows.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path
from typing import Any, Iterator

import numpy as np
import torch

from .._io import stable_hash
from ..config import ConfigError
from ..datasets import DatasetFormatError
from ..datasets.types import Dataset
from ..encoders import spread_sigma_scale
from ..features.sift import prepare_gray
from ..rerank import RerankConfig, fuse_order, inlier_count, local_features, order_by_inliers
from ..rerank_dense import DenseGridConfig, grid_layout, image_grids, pair_scores
from ..retrieval import KeyframeDatabase, correct_by_frames, recall_at_k
from ..sequence import normalize_rows, sequence_scores
from .kind_world_vision import full_dim, variants
from .map_split import SIGMA_GAPS, map_split_rerank, pick_near_prior, runs_recall, split_shortlists
from .parts import Part, Unit
from .results import Row
from .sweep_config import QUERY_TRAVERSAL, DatasetSpec, SweepConfig
from .vision import Variant, cached_codebook, encode_variants, load_features, project_pca, variant_encoders

__all__ = ["CorridorRunner", "map_traversals", "SPREAD_SCENARIO"]

SPREAD_SCENARIO = "retrieval-sigma-spread"  # SSA-VLAD's rows at the spread rule's sigma (encoder.sigma_rule)


def map_traversals(spec: DatasetSpec, cfg: SweepConfig, present: set[str]) -> list[str]:
    """The traversals that train the codebook (and any PCA): the dataset's ``train_on``, else
    ``codebook.train_on``, else (the default ``[train]``, absent from Corridor) the map ``[db]``.
    ``query`` only when ``codebook.transductive`` is set (checked again here, not only in the
    config, so no path around it trains on the test queries)."""
    train_on = list(spec.train_on or cfg.codebook.train_on)
    if not spec.train_on and train_on == ["train"] and "train" not in present:
        train_on = ["db"]
    if QUERY_TRAVERSAL in train_on and not cfg.codebook.transductive:
        raise ValueError(f"{spec.name}: train_on {train_on} holds the queries; map-only unless "
                         f"codebook.transductive is true")
    return train_on


class CorridorRunner:
    """The units of one Corridor-like dataset (frames with ``db`` / ``query`` traversals and
    correspondences)."""

    def __init__(self, spec: DatasetSpec, ds: Dataset, cfg: SweepConfig, cache: Path, timer: Any,
                 progress: bool, unit_config: dict) -> None:
        self.spec, self.ds, self.cfg, self.cache, self.timer = spec, ds, cfg, cache, timer
        t0 = time.perf_counter()
        self.sets = load_features(ds, cfg.sift, cache_dir=cache, workers=cfg.workers, progress=progress)
        timer.add("features (SIFT)", t0)
        self.train_on = map_traversals(spec, cfg, {t for s in self.sets.values() for t in s.frames.traversal})
        train = [d for s in self.sets.values() for d, tr in zip(s.features.descriptors, s.frames.traversal)
                 if tr in self.train_on]
        if not train:
            raise ValueError(f"{spec.name}: no frames of traversal(s) {self.train_on} to train the codebook "
                             f"on (set train_on in the dataset entry)")
        self.train = np.concatenate(train)
        self.descriptor_dim = int(self.train.shape[1])
        self.fingerprint = stable_hash(ds.name, [(n, s.features.files_hash()) for n, s in self.sets.items()])
        self.calibration: dict = {}
        self._local: dict[str, list] = {}       # re-ranking: local features per set, extracted once
        self._grids: dict[str, list] = {}       # dense-grid re-ranking: descriptor grids per set
        self._layout: list = []                  # ... and their grid layout (rerank_dense.grid_layout)
        self._inliers: dict[tuple[int, int], float] = {}  # (query, db) -> inliers or dense score
        self._map_inliers: dict[tuple[int, int], int] = {}  # (db, db) -> inliers, for the map split
        self._samples: dict[str, np.ndarray] = {}  # the current unit's figure samples
        self._split: list | None = None            # the current unit's map split (_map_split)
        self._variant, self._strip_now = 0, False
        r = cfg.retrieval
        self.dense = r.rerank_model == "dense-grid"
        self.rerank_cfg = RerankConfig(k=r.rerank_k, model="fundamental" if self.dense else r.rerank_model,
                                       threshold=r.rerank_threshold, mutual=r.rerank_mutual)
        self.dense_cfg = DenseGridConfig(k=max(1, r.rerank_k), radius_px=r.rerank_radius)
        if cfg.retrieval.rerank_k > 0:
            t0 = time.perf_counter()
            rc = self.rerank_cfg
            if self.dense:
                self._grids = self._dense_grids()
            else:
                self._local = {n: [local_features(p, rc) for p in s.frames.image]
                               for n, s in self.sets.items()}
            timer.add("rerank features", t0)
        self._units = [Unit.make(spec.name, f"K{K}_seed{sd}", self.fingerprint, unit_config, K, sd,
                                 self.train_on, K=K, seed=sd) for K in cfg.ks for sd in cfg.seeds]

    def _dense_grids(self) -> dict[str, list]:
        """Every set's dense descriptors as grids (:func:`~ssavlad_torch.rerank_dense.image_grids`);
        the images must share one size and carry the full grid (an error names the first file that
        does not)."""
        sift, grids = self.cfg.sift, {}
        shape = prepare_gray(next(iter(self.sets.values())).frames.image[0], sift).shape
        self._layout = grid_layout(*shape, sift.dense_sizes, sift.dense_step)
        n = sum(g.ny * g.nx for g in self._layout)
        for name, s in self.sets.items():
            for p, d in zip(s.frames.image, s.features.descriptors):
                if len(d) != n:  # a user's data: one line in the CLI (DatasetFormatError)
                    raise DatasetFormatError(f"{p}: {len(d)} dense descriptors where the "
                                             f"{shape[1]}x{shape[0]} images have {n}; rerank_model "
                                             f"dense-grid needs one image size")
            grids[name] = image_grids(s.features.descriptors, self._layout)
        return grids

    def units(self) -> list[Unit]:
        return list(self._units)

    def run(self, pending: list[Unit]) -> Iterator[tuple[Unit, Part]]:
        for u in pending:
            t0 = time.perf_counter()
            self._samples: dict[str, np.ndarray] = {}
            rows = self._unit(u.K, u.seed)
            self.timer.add("corridor", t0)
            yield u, (rows, self._samples)

    def _unit(self, K: int, seed: int) -> list[Row]:
        cfg, sets = self.cfg, self.sets
        cb = cached_codebook(self.train, K, seed, cfg.codebook, cache_dir=self.cache,
                             key={"dataset": self.fingerprint, "train_on": self.train_on,
                                  "sift": cfg.sift.as_dict()},
                             feature_type=cfg.sift.feature_type)
        db = next(n for n, s in sets.items() if "db" in set(s.frames.traversal))
        q = next(n for n, s in sets.items() if "query" in set(s.frames.traversal))
        vs, spread = variants(cfg), self._spread(cb, K, seed)
        if spread is not None:
            vs.append(Variant("SSA-VLAD", spread[0]))
        encs = variant_encoders(cb, vs, cfg.encoder)
        vecs = encode_variants(encs, {db: sets[db], q: sets[q]})
        self._split = self._map_split(vs, K, seed, db)
        rows: list[Row] = []
        for n, (v, enc, raw) in enumerate(zip(vs, encs, vecs)):
            self._variant = n
            for pdim in [None, *cfg.pca_dims]:
                if pdim is not None and pdim >= len(sets[db].frames):
                    continue  # PCA needs more map images than dimensions
                # PCA (whitened) fitted on the map (db) vectors only: the map-only protocol
                vv = raw if pdim is None else project_pca(enc, raw, [db], pdim, whiten=cfg.encoder.pca_whiten,
                                                          reg=cfg.encoder.pca_reg)
                dim = full_dim(K, cb.D) if pdim is None else pdim
                self._strip_now = pdim is None and n == 0 and seed == cfg.seeds[0]
                vrows = self._variant_rows(v, K, dim, seed, vv, db, q)
                is_spread = spread is not None and n == len(vs) - 1
                if is_spread:
                    vrows = [dataclasses.replace(r, scenario=SPREAD_SCENARIO) for r in vrows]
                rows += vrows
                if pdim is None:
                    label = (f"SSA-VLAD (sigma by spread {cfg.encoder.sigma_spread:g})" if is_spread
                             else v.label)
                    self._samples[f"rank:K{K}:{label}"] = self._ranks(vv[q] @ vv[db].T, vv[q])
        if cfg.encoder.sigma_rule == "map-split" and "SSA-VLAD" in cfg.methods:
            rows += self._sigma_map_rows(rows, vs, K, seed)
        if spread is not None:
            row = lambda m, val: Row(self.spec.name, "SSA-VLAD", "sigma-spread", K,  # noqa: E731
                                     full_dim(K, cb.D), math.nan, seed, m, val)
            rows += [row("sigma_spread_factor", spread[0]), row("sigma_spread_centers_count", spread[1])]
        return rows

    def _spread(self, cb: Any, K: int, seed: int) -> tuple[float, float] | None:
        """The spread sigma rule (``encoder.sigma_rule: spread``): ``(scale, mean perplexity)`` from
        the codebook's training (map) descriptors alone, or None when the rule is off."""
        e = self.cfg.encoder
        if e.sigma_rule != "spread" or "SSA-VLAD" not in self.cfg.methods:
            return None
        try:
            return spread_sigma_scale(cb, self.train, e.sigma_spread, radius=e.radius)
        except ValueError as err:  # a target this codebook cannot reach: the config's value
            raise ConfigError(f"encoder.sigma_spread (K = {K}, seed {seed}): {err}") from None

    def _map_split(self, vs: list, K: int, seed: int, db: str) -> list | None:
        """The map traversal's split retrieval (:func:`~.map_split.split_shortlists`) of every variant,
        when a map-split rule needs it (``encoder.sigma_rule``, ``retrieval.rerank_fusion``)."""
        cfg, e = self.cfg, self.cfg.encoder
        if e.sigma_rule != "map-split" and not (cfg.retrieval.rerank_fusion == "map-split"
                                                 and cfg.retrieval.rerank_k > 0):
            return None
        opts = e.flat_options()
        return split_shortlists(self.sets[db].features.descriptors, [(v.method, v.sigma) for v in vs], k=K,
                                seed=seed, encoder=opts, backend=cfg.codebook.backend, gap=list(SIGMA_GAPS),
                                shifts=True, shortlist=max(1, cfg.retrieval.rerank_k))

    def _sigma_map_rows(self, rows: list[Row], vs: list, K: int, seed: int) -> list[Row]:
        """The map-split sigma rule (:func:`~.map_split.map_split_sigma`, here on this unit's K and
        seed): its pseudo-query recall of every candidate (scenario ``map-split``), the pick
        (``sigma_map_split_factor``), and the pick's test rows again as scenario
        ``retrieval-sigma-map`` (the headline SSA-VLAD row)."""
        name, dim = self.spec.name, full_dim(K, self.descriptor_dim)
        scores = {v.sigma: runs_recall(self._split, n) for n, v in enumerate(vs) if v.method == "SSA-VLAD"}
        chosen = pick_near_prior(scores)
        row = lambda s, m, val: Row(name, "SSA-VLAD", "map-split", K, dim, s, seed, m, val)  # noqa: E731
        out = [row(s, "recall@1", val) for s, val in scores.items()]
        out.append(row(math.nan, "sigma_map_split_factor", chosen))
        out += [dataclasses.replace(r, scenario="retrieval-sigma-map") for r in rows
                if r.method == "SSA-VLAD" and r.scenario == "retrieval" and r.dim == dim
                and math.isclose(r.sigma, chosen)]
        return out

    def _variant_rows(self, v: Any, K: int, dim: int, seed: int, vv: dict[str, torch.Tensor], db: str,
                      q: str) -> list[Row]:
        """Recall@1/@5, the optional re-ranking and sequence recalls, and the top match's frame error
        of one encoder variant's vectors ``vv``."""
        cfg, name = self.cfg, self.spec.name
        kmax = max(5, cfg.retrieval.k)
        _, idx = KeyframeDatabase(vv[db], backend=cfg.retrieval.backend).search(vv[q], kmax)
        # A query image without features has a zero vector: no answer (a miss), never "index 0".
        valid = (vv[q].abs().sum(1) > 0).cpu()
        correct = correct_by_frames(idx, self.ds.correspondences, cfg.retrieval.frame_tolerance)
        correct &= valid.unsqueeze(1)
        sig = math.nan if v.sigma is None else v.sigma
        rows = [Row(name, v.method, "retrieval", K, dim, sig, seed, f"recall@{kk}", val)
                for kk, val in recall_at_k(correct, (1, 5)).items()]
        rows += [Row(name, v.method, "retrieval", K, dim, sig, seed, m, val)
                 for m, val in self._extras(vv[q] @ vv[db].T, db, q, valid).items()]
        rows.append(Row(name, v.method, "retrieval", K, dim, sig, seed, "queries_without_features",
                        float((~valid).sum())))
        # frame error of the top match: frames between it and the nearest correct reference frame
        ferr = [min(abs(int(idx[i, 0]) - r) for r in refs)
                for i, refs in enumerate(self.ds.correspondences) if refs and valid[i]]
        rows.append(Row(name, v.method, "retrieval", K, dim, sig, seed, "frame_err_mean",
                        float(np.mean(ferr)) if ferr else math.nan))
        return rows

    def _extras(self, sim: torch.Tensor, db: str, q: str, valid: torch.Tensor) -> dict[str, float]:
        """``recall@1_rerank`` (top-k spatially verified; with ``rerank_fusion: map-split`` the fused
        order, its weight ``rerank_map_split_factor`` and ``recall@1_rerank_inliers`` beside it) and
        ``recall@1_seq_causal`` / ``recall@1_seq_lag`` (SeqSLAM window ``seq_length``) when switched on."""
        r, out = self.cfg.retrieval, {}
        corr, tol = self.ds.correspondences, r.frame_tolerance
        if r.rerank_k > 0:
            t0 = time.perf_counter()
            k = min(r.rerank_k, sim.shape[1])
            short = sim.topk(k, dim=1).indices.cpu().numpy()
            inl = self._verify(short, db, q)
            orders = {"recall@1_rerank_inliers": order_by_inliers(short, inl)}
            if r.rerank_fusion == "map-split":
                w, _ = map_split_rerank(self._split, self._variant, lambda a, b: self._map_pair(db, a, b))
                z = torch.gather(normalize_rows(sim.double()), 1, torch.from_numpy(short)).cpu().numpy()
                orders["recall@1_rerank"] = order_by_inliers(short, inl) if math.isinf(w) else \
                    fuse_order(short, z, inl, w)
                out["rerank_map_split_factor"] = w
            else:
                orders["recall@1_rerank"] = orders.pop("recall@1_rerank_inliers")
            oks = {}
            for m, o in [("top", short), *orders.items()]:
                ok = correct_by_frames(torch.from_numpy(o[:, :1].copy()), corr, tol) & valid.unsqueeze(1)
                oks[m] = ok[:, 0].numpy()
                if m != "top":
                    out[m] = recall_at_k(ok, (1,))[1]
            if self._strip_now:
                self._strip(short[:, 0], orders["recall@1_rerank"][:, 0],
                            np.stack([oks["top"], oks["recall@1_rerank"]], 1), db, q)
            self.timer.add("rerank (dense grid)" if self.dense else "rerank (RANSAC)", t0)
        if r.seq_length > 0:
            for mode in ("causal", "lag"):
                sc = sequence_scores(sim, r.seq_length, mode, velocities=r.seq_velocities)
                top = sc.argmax(1, keepdim=True)
                ok = correct_by_frames(top, corr, tol) & valid.unsqueeze(1)
                out[f"recall@1_seq_{mode}"] = recall_at_k(ok, (1,))[1]
        return out

    def _verify(self, short: np.ndarray, db: str, q: str) -> np.ndarray:
        """(Q, k) verification scores of the shortlists ``short``: RANSAC inliers (one OpenCV call per
        pair) or the dense score (all new pairs in one batch); each (query, map) pair is computed
        once for all variants of the run."""
        missing = sorted({(i, int(j)) for i in range(len(short)) for j in short[i]} - self._inliers.keys())
        if not self.dense:
            for i, j in missing:
                self._inliers[(i, j)] = inlier_count(self._local[q][i], self._local[db][j], self.rerank_cfg)
        elif missing:
            qi, dj = np.array(missing).T
            sc = pair_scores(self._grids[q], self._grids[db], qi, dj, self._layout, self.dense_cfg)
            self._inliers.update(zip(missing, sc.tolist()))
        return np.array([[self._inliers[(i, int(j))] for j in row] for i, row in enumerate(short)])

    def _ranks(self, sim: torch.Tensor, vq: torch.Tensor) -> np.ndarray:
        """(Q,) rank (1-based) of each query's first correct map frame; ``inf`` without features."""
        order = sim.argsort(1, descending=True).cpu()
        ok = correct_by_frames(order, self.ds.correspondences, self.cfg.retrieval.frame_tolerance)
        rank = np.where(ok.any(1).numpy(), ok.float().argmax(1).numpy() + 1.0, np.inf)
        rank[~(vq.abs().sum(1) > 0).cpu().numpy()] = np.inf
        return rank

    def _strip(self, top: np.ndarray, verified: np.ndarray, ok: np.ndarray, db: str, q: str) -> None:
        """The example strip's samples (:mod:`.corridor_figures`): evenly spaced queries, their top
        and verified matches as gray images."""
        from ..features import read_image, to_gray_uint8
        from .corridor_figures import STRIP_QUERIES

        gray = lambda p: to_gray_uint8(read_image(p), color_order="bgr").astype(np.float32)  # noqa: E731
        qi = np.linspace(0, len(top) - 1, STRIP_QUERIES).round().astype(int)
        imgs = {"query": [self.sets[q].frames.image[i] for i in qi],
                "top": [self.sets[db].frames.image[int(top[i])] for i in qi],
                "verified": [self.sets[db].frames.image[int(verified[i])] for i in qi]}
        for k, paths in imgs.items():
            ims = [gray(p) for p in paths]
            if len({im.shape for im in ims}) == 1:
                self._samples[f"strip:{k}"] = np.stack(ims)
        self._samples["strip:ok"] = ok[qi].astype(np.float32)

    def _map_pair(self, db: str, a: int, b: int) -> int:
        """Inliers between map frames ``a`` and ``b`` (cached; the map split's pseudo-queries)."""
        if (a, b) not in self._map_inliers:
            self._map_inliers[(a, b)] = inlier_count(self._local[db][a], self._local[db][b], self.rerank_cfg)
        return self._map_inliers[(a, b)]

    def collect(self, parts: dict[Unit, Part]) -> tuple[list[Row], dict[str, np.ndarray]]:
        """Every unit's rows; the figures' samples: ranks pooled over the units (seeds), the strip
        of the first unit that has one."""
        samples: dict[str, np.ndarray] = {}
        for u in self._units:
            for k, v in parts[u][1].items():
                if k.startswith("rank:"):
                    samples[k] = np.concatenate([samples[k], v]) if k in samples else v
                elif k not in samples:
                    samples[k] = v
        return [r for u in self._units for r in parts[u][0]], samples
