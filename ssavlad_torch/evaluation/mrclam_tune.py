"""Fit the MRCLAM filter's noise on one dataset: motion noise (Eq. 19) and range-bearing noise, by
the innovation likelihood, many candidate settings in one batched filter call.

The objective (``objective="nll"``, the default) is the negative log-likelihood of the
measurements under the filter, by the prediction-error decomposition: each sighting's innovation
``y = z - h(x_k|k-1)`` is Gaussian with covariance ``S = H P H^T + R`` if the model is right, so

    NLL = sum over sightings of 0.5 (min(NIS, g) + log det S + m log 2 pi),    NIS = y^T S^-1 y,

where ``g`` is the chi-square gate (:attr:`~.mrclam.RangeBearingConfig.gate`, a fixed quantile,
not tuned): a sighting the gate rejects (a misread barcode, a reflection) contributes the
likelihood at the gate's edge, so one outlier cannot inflate the fitted noise. Both parts of the
noise enter ``S`` (the motion noise through ``P``), so both are identified; the objective needs no
ground truth. ``objective="rmse"`` instead minimises the position RMSE against ground truth
(reported beside the NLL either way), for comparison.

The search (:func:`tune_mrclam`) works in log space over a few physically meaningful parameters
(:data:`PARAMETERS`): a batched response-surface search with a trust region. Each round scores 64
settings around the best setting so far (the axial points and scrambled Sobol points of a box,
and the last round's proposals: the minimum of its fitted quadratic within balls of growing
radius) times B robots in one :func:`~ssavlad_torch.fusion.run_filter` call. The box narrows to
+-15 % in log space after a round that found a better setting and halves after one that did not.
The answer is the best setting scored in any round.

Everything else of the config (grid, gate, initial covariance, re-acquisition) is taken as given.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass
from typing import Any, Callable, Literal, Sequence

import numpy as np
import torch

from ..datasets.types import Dataset, Odometry, PoseTrack, RobotSightings, Sightings
from ..ekf import chi2_quantile
from ..fusion import Reacquire, run_filter
from ..motion import DiffDrive
from .metrics import position_errors
from .mrclam import MrclamConfig, MrclamSetup, _range_bearing_stream, prepare_mrclam

__all__ = ["PARAMETERS", "default_params", "TuneResult", "RowwiseDiffDrive", "subset_dataset",
           "evaluate_settings",
           "tune_mrclam"]

logger = logging.getLogger(__name__)

# name -> (config section, keys set to its value). k_x = k_y: translation noise has no preferred axis.
PARAMETERS: dict[str, tuple[str, tuple[str, ...]]] = {
    "k_xy": ("motion", ("k_x", "k_y")),
    "k_s_theta": ("motion", ("k_s_theta",)),
    "k_theta_theta": ("motion", ("k_theta_theta",)),
    "sigma_range": ("range_bearing", ("sigma_range",)),
    "sigma_range_per_m": ("range_bearing", ("sigma_range_per_m",)),
    "sigma_bearing": ("range_bearing", ("sigma_bearing",)),
    # The velocity model's control-space noise (DiffDrive's alpha).
    "alpha1": ("motion", ("alpha1",)),
    "alpha2": ("motion", ("alpha2",)),
    "alpha3": ("motion", ("alpha3",)),
    "alpha4": ("motion", ("alpha4",)),
}


class RowwiseDiffDrive(DiffDrive):
    """:class:`~ssavlad_torch.motion.DiffDrive` with its four Eq. 19 coefficients, and optionally
    its four velocity-model alphas, given per trajectory (each a (N,) tensor): N filter rows with N
    noise settings in one batched run.

    ``propagate`` evaluates ``step_terms`` on (N W) rows, trajectory-major; the coefficients are
    repeated to match. Input (wheel-travel) noise is not supported (it stays 0).
    """

    def __init__(self, wheel_base: float, k_x: torch.Tensor, k_y: torch.Tensor, k_s_theta: torch.Tensor,
                 k_theta_theta: torch.Tensor, alpha: Sequence[torch.Tensor] | None = None) -> None:
        rows = None if alpha is None else torch.stack([torch.as_tensor(a, dtype=torch.float64)
                                                       for a in alpha])
        use_alpha = rows is not None and bool((rows != 0).any())
        super().__init__(wheel_base, k_x=1.0, k_y=1.0, k_s_theta=1.0, k_theta_theta=0.0,
                         alpha=(1.0, 1.0, 1.0, 1.0) if use_alpha else (0.0, 0.0, 0.0, 0.0))
        self.coeffs = torch.stack([torch.as_tensor(k, dtype=torch.float64) for k in
                                   (k_x, k_y, k_s_theta, k_theta_theta)])  # (4, N)
        self.alpha_rows = rows if use_alpha else None  # (4, N)
        for c in (self.coeffs, rows):
            if c is not None and (bool((c < 0).any()) or not bool(torch.isfinite(c).all())):
                raise ValueError("RowwiseDiffDrive: coefficients must be finite and >= 0")
        if rows is not None and rows.shape != self.coeffs.shape:
            raise ValueError(f"RowwiseDiffDrive: alpha rows {tuple(rows.shape)}, "
                             f"expected {tuple(self.coeffs.shape)}")

    def _per_row(self, c: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        N = c.shape[1]
        if like.shape[0] % N:
            raise ValueError(f"RowwiseDiffDrive: {like.shape[0]} rows for {N} coefficient rows")
        return c.to(device=like.device, dtype=like.dtype).repeat_interleave(like.shape[0] // N, dim=1)

    def control_variance(self, s: torch.Tensor, dth: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        a = self._per_row(self.alpha_rows, s)
        s2, d2 = s * s, dth * dth
        return a[0] * s2 + a[1] * d2, a[2] * s2 + a[3] * d2

    def step_terms(self, x: torch.Tensor, u: torch.Tensor, *, need_G: bool = False):
        t = super().step_terms(x, u, need_G=need_G)  # unit k_x, k_y, k_s_theta; k_theta_theta 0
        k = self._per_row(self.coeffs, x)
        dth = ((u[:, 1] - u[:, 0]) * (1.0 / self.wheel_base)).abs()
        q = (k[0] * t.q[0], k[1] * t.q[1], k[2] * t.q[2] + k[3] * dth)
        return t._replace(q=q)


@dataclass
class TuneResult:
    """What :func:`tune_mrclam` chose and how.

    Attributes:
        config: the input config with the fitted values set.
        values: the fitted parameters, by :data:`PARAMETERS` name.
        objective: ``"nll"`` or ``"rmse"``; score: its value at ``values`` (NLL per sighting, or m).
        start_score: its value at the input config.
        rmse, start_rmse: the position RMSE (m) of the filter at ``values`` and at the input config
            (reported, not optimised, with ``objective="nll"``).
        history: per round, the centre, the step factor and the best score so far.
        evaluations: settings evaluated; seconds: wall time.
    """

    config: MrclamConfig
    values: dict[str, float]
    objective: str
    score: float
    start_score: float
    rmse: float
    start_rmse: float
    history: list[dict[str, Any]]
    evaluations: int
    seconds: float


def _cut(a: np.ndarray, t: np.ndarray, lo: float, hi: float) -> np.ndarray:
    return a[(t >= lo) & (t <= hi)]


def subset_dataset(dataset: Dataset, robots: Sequence[str] | None = None,
                   time_fraction: tuple[float, float] = (0.0, 1.0)) -> Dataset:
    """A copy of ``dataset`` with only ``robots`` (names, e.g. ``["Robot1", "Robot2"]``; None: all)
    and only the fraction ``time_fraction = (a, b)`` of each robot's run in time (its overlap of
    odometry and ground truth, e.g. ``(0, 0.5)`` the first half): for tuning on one part and
    evaluating on another. A robot without odometry or ground truth, or whose two do not overlap in
    time, is kept whole.

    Raises:
        KeyError: an unknown robot name. ValueError: a bad fraction, or one that leaves a robot
            fewer than 2 odometry or ground-truth rows (naming the robot).
    """
    a, b = (float(v) for v in time_fraction)
    if not 0.0 <= a < b <= 1.0:
        raise ValueError(f"time_fraction: expected 0 <= a < b <= 1, got {time_fraction}")
    logs = [dataset.robot(n) for n in robots] if robots is not None else list(dataset.robots)
    out = []
    for r in logs:
        if r.odometry is None or r.ground_truth is None or (a, b) == (0.0, 1.0):
            out.append(r)
            continue
        t0 = max(r.odometry.t[0], r.ground_truth.t[0])
        t1 = min(r.odometry.t[-1], r.ground_truth.t[-1])
        if t1 <= t0:  # no overlap to cut: kept whole, for prepare_mrclam's error naming the robot
            out.append(r)
            continue
        lo, hi = t0 + a * (t1 - t0), t0 + b * (t1 - t0)
        od, gt, s, rs = r.odometry, r.ground_truth, r.sightings, r.robot_sightings
        kept = min(int(((t >= lo) & (t <= hi)).sum()) for t in (od.t, gt.t))
        if kept < 2:
            raise ValueError(f"{r.name}: the fraction {a:g}-{b:g} of its run ({hi - lo:.3g} s) holds {kept} "
                             "odometry or ground-truth row(s); at least 2 are needed")
        out.append(dataclasses.replace(
            r, odometry=Odometry(*(_cut(v, od.t, lo, hi) for v in (od.t, od.v, od.omega))),
            ground_truth=PoseTrack(*(_cut(v, gt.t, lo, hi) for v in (gt.t, gt.x, gt.y, gt.theta))),
            sightings=None if s is None else Sightings(
                *(_cut(v, s.t, lo, hi) for v in (s.t, s.landmark, s.range, s.bearing, s.rel_theta))),
            robot_sightings=None if rs is None else RobotSightings(
                *(_cut(v, rs.t, lo, hi) for v in (rs.t, rs.subject, rs.range, rs.bearing)))))
    suffix = "" if (a, b) == (0.0, 1.0) else f"[t {a:g}-{b:g}]"
    names = "" if robots is None else "[" + ",".join(robots) + "]"
    return dataclasses.replace(dataset, name=dataset.name + names + suffix, robots=out)


def _settings_tensor(cfg: MrclamConfig, settings: Sequence[dict[str, float]]) -> dict[str, torch.Tensor]:
    """(C,) per parameter: each setting's value, the config's where a setting does not name it."""
    out = {}
    for name, (section, keys) in PARAMETERS.items():
        base = float(getattr(getattr(cfg, section), keys[0]))
        out[name] = torch.tensor([float(s.get(name, base)) for s in settings], dtype=torch.float64)
    return out


def evaluate_settings(setup: MrclamSetup, settings: Sequence[dict[str, float]]) -> dict[str, torch.Tensor]:
    """Score C noise settings on every robot of ``setup`` in one batched filter run (C B rows).

    Args:
        setup: :func:`~.mrclam.prepare_mrclam`'s batched inputs (its config supplies everything a
            setting does not name, and the gate).
        settings: C dicts of :data:`PARAMETERS` values.

    Returns:
        (C,) scores each, lower is better: ``"nll"``, the gated innovation NLL per sighting (module
        docstring), and ``"rmse"``, the pooled position RMSE over the robots (m; a by-product:
        where ground truth exists).
    """
    cfg, B, C = setup.cfg, setup.grid.batch_size, len(settings)
    v = _settings_tensor(cfg, settings)
    rows = torch.arange(B).repeat(C)  # setting-major: row c B + b is robot b under setting c
    per_row = {k: t.repeat_interleave(B) for k, t in v.items()}
    motion = RowwiseDiffDrive(setup.motion.wheel_base, per_row["k_xy"], per_row["k_xy"],
                              per_row["k_s_theta"], per_row["k_theta_theta"],
                              alpha=[per_row[f"alpha{i}"] for i in range(1, 5)])
    stream = _range_bearing_stream(setup).take(rows)
    sr = per_row["sigma_range"][:, None] + per_row["sigma_range_per_m"][:, None] * torch.nan_to_num(
        setup.s_range[rows])
    R = torch.zeros_like(stream.R)
    R[..., 0, 0] = sr**2
    R[..., 1, 1] = per_row["sigma_bearing"][:, None] ** 2
    stream = dataclasses.replace(stream, R=R)
    rc = cfg.reacquire
    reacq = Reacquire(after=rc.after, var_xy=rc.var_xy, var_theta=rc.var_theta) if rc.enabled else None
    res = run_filter(setup.grid.take(rows), motion, setup.x0[rows], setup.P0, [stream], reacquire=reacq,
                     record_cov=False, layout="batch_last")
    err, ok = position_errors(res.x[..., :2], setup.truth[rows][..., :2], setup.truth_valid[rows])
    sq = torch.where(ok, err, torch.zeros_like(err)).pow(2).view(C, -1).sum(1)
    rmse = torch.sqrt(sq / ok.view(C, -1).sum(1).clamp_min(1))
    nis, ll = res.nis["landmarks"], res.log_likelihood["landmarks"]
    seen = ~torch.isnan(ll)
    if cfg.range_bearing.gate is not None:  # a rejected sighting counts at the gate's edge
        g = float(chi2_quantile(float(cfg.range_bearing.gate), 2))
        ll = torch.where(seen & (nis > g), ll + 0.5 * (nis - g), ll)
    nll = -torch.where(seen, ll, torch.zeros_like(ll)).view(C, -1).sum(1)
    return {"nll": nll / seen.view(C, -1).sum(1).clamp_min(1), "rmse": rmse}


def _quadratic_terms(d: np.ndarray) -> np.ndarray:
    """Design matrix of a full quadratic in p variables: 1, d_i, d_i d_j (i <= j); (N, 1 + p + p(p+1)/2)."""
    iu = np.triu_indices(d.shape[1])
    return np.concatenate([np.ones((len(d), 1)), d, d[:, iu[0]] * d[:, iu[1]]], 1)


# The half-width (log space) of the search box after a round that found a better setting: the range
# over which the NLL is near enough a quadratic for the fitted model's minimum to be worth scoring
# (on simulated runs a +-3x box gave proposals worse than the centre; +-15 % gave the winners).
_MODEL_RADIUS = 0.15
# Proposals per round: the model's minimum within balls of radius r / 2, r, 2 r, ... 16 r.
_STEPS = 6


def _trust_region_step(g: np.ndarray, A: np.ndarray, radius: float) -> np.ndarray:
    """The minimiser of the model ``g.x + x^T A x / 2`` over the ball ``|x| <= radius`` (More and
    Sorensen: ``x = -(A + mu I)^-1 g`` with the smallest ``mu >= max(0, -lambda_min)`` that keeps
    ``x`` in the ball, by bisection on ``mu``): a descent step even where ``A`` is indefinite or
    ill-conditioned (a per-coordinate clip of the Newton step is not).

    >>> g, A = np.array([-2.0, 1.0]), np.diag([1.0, 2.0])
    >>> _trust_region_step(g, A, 10.0).round(6).tolist()  # the Newton step -A^-1 g
    [2.0, -0.5]
    >>> x = _trust_region_step(g, A, 0.5)  # on the boundary
    >>> round(float(np.linalg.norm(x)), 9), bool(x @ g < 0)
    (0.5, True)
    """
    lam, V = np.linalg.eigh(A)
    gt = V.T @ g
    scale = max(float(np.abs(lam).max()), 1e-300)
    if lam.min() > 1e-12 * scale:
        x = -(V @ (gt / lam))
        if np.linalg.norm(x) <= radius:
            return x
    lo = max(0.0, -float(lam.min())) + 1e-12 * scale
    hi = lo + float(np.linalg.norm(g)) / radius + scale
    # |x(mu)| decreases in mu; halve [lo, hi] to machine precision. (In More and Sorensen's "hard
    # case", g orthogonal to lambda_min's eigenvector, the step stays inside the ball: still downhill.)
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        if np.linalg.norm(gt / (lam + mid)) > radius:
            lo = mid
        else:
            hi = mid
    return -(V @ (gt / (lam + hi)))


def _model_steps(logs: np.ndarray, scores: np.ndarray, centre: np.ndarray, radius: float,
                 most: int = _STEPS) -> np.ndarray:
    """The next round's proposals, (K, p) points in log space, K = min(:data:`_STEPS`, most).

    A full quadratic fitted to the round's (logs (N, p), scores (N,)) by least squares, weighted
    ``1 / (1 + ((s - s_min) / (s_median - s_min))^2)`` so that the points near the minimum count
    most (far out in a wide box the NLL is nowhere near a quadratic); then its minimum within
    balls of radius ``radius / 2, radius, ..., 16 radius`` around ``centre``
    (:func:`_trust_region_step`): a line search along the trust-region path, scored in the same
    batched run as the next box.
    """
    ok = np.isfinite(scores)
    s, d = scores[ok], logs[ok] - logs[0]
    p = logs.shape[1]
    if len(s) < (p + 1) * (p + 2) // 2:  # too few finite scores to fit a quadratic: no proposals
        return np.zeros((0, p))
    spread = max(float(np.median(s) - s.min()), 1e-300)
    w = np.sqrt(1.0 / (1.0 + ((s - s.min()) / spread) ** 2))
    coef = np.linalg.lstsq(_quadratic_terms(d) * w[:, None], s * w, rcond=None)[0]
    A = np.zeros((p, p))
    A[np.triu_indices(p)] = coef[1 + p:]
    A = A + A.T  # the Hessian: diagonal 2 c_ii, off-diagonal c_ij
    g = coef[1:1 + p] + A @ (centre - logs[0])  # the model's gradient at the centre
    steps = [centre + _trust_region_step(g, A, radius * 2.0 ** (j - 1)) for j in range(min(_STEPS, most))]
    return np.stack(steps) if steps else np.zeros((0, p))


def _next_radius(radius: float, moved: bool) -> float:
    """The next round's box half-width (log space): at most :data:`_MODEL_RADIUS` while the search
    finds better settings, halved after a round that did not (a trust region)."""
    return min(radius, _MODEL_RADIUS) if moved else 0.5 * radius


def _design(p: int, n: int, seed: int) -> np.ndarray:
    """(n, p) points in [-1, 1]^p: the centre, the 2 p axial points, then scrambled Sobol points."""
    axial = np.concatenate([np.eye(p), -np.eye(p)])
    m = max(n - 1 - 2 * p, 0)
    sob = np.zeros((0, p))  # n = 1 + 2 p, the smallest allowed: no Sobol points (SobolEngine.draw(0) raises)
    if m:
        sob = torch.quasirandom.SobolEngine(p, scramble=True, seed=seed).draw(m, dtype=torch.float64).numpy()
    return np.concatenate([np.zeros((1, p)), axial, 2.0 * sob - 1.0])


def default_params(cfg: MrclamConfig) -> list[str]:
    """What :func:`tune_mrclam` fits unless told: every :data:`PARAMETERS` entry that is on (> 0)
    in ``cfg`` (a noise term switched off stays off; the search is in log space)."""
    start = _settings_tensor(cfg, [{}])
    return [k for k in PARAMETERS if float(start[k][0]) > 0]


def _check_params(params: Sequence[str]) -> None:
    bad = [p for p in params if p not in PARAMETERS]
    if bad or not params:
        raise ValueError(f"params: unknown {bad}; choose from {list(PARAMETERS)}")


def _check_search(params: Sequence[str], objective: str, rounds: int, factor: float, candidates: int) -> None:
    """Raise on settings :func:`tune_mrclam` cannot search with, naming the argument."""
    _check_params(params)
    if objective not in ("nll", "rmse"):
        raise ValueError(f"objective: expected 'nll' or 'rmse', got {objective!r}")
    p = len(params)
    if rounds < 1 or not factor > 1.0 or candidates < 1 + 2 * p:
        raise ValueError(f"expected rounds >= 1, factor > 1, candidates >= {1 + 2 * p}; "
                         f"got {rounds}, {factor}, {candidates}")


def _start_values(cfg: MrclamConfig, params: Sequence[str]) -> list[float]:
    """The config's value of each of ``params``, in order; raises on one that is not > 0 (the search
    works in log space)."""
    start = {k: float(v[0]) for k, v in _settings_tensor(cfg, [{}]).items() if k in params}
    for k, val in start.items():
        if not val > 0:
            raise ValueError(f"{k}: the starting value must be > 0 to search in log space, got {val}")
    return [start[k] for k in params]


def _score_round(
    setup: MrclamSetup, params: Sequence[str], objective: str, centre: np.ndarray, radius: float,
    steps: np.ndarray, candidates: int, seed: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One search round in one batched filter run.

    Args:
        setup: the batched inputs; params: the p parameters searched.
        centre: (p,) log values, the best setting so far; radius: the box half-width in log space.
        steps: (S, p) the last round's model proposals in log space (:func:`_model_steps`; S may be 0).
        candidates: settings scored, ``steps`` included; seed: of the design's Sobol points.

    Returns:
        The (candidates, p) log settings (the centre first, ``steps`` last), their ``objective``
        scores and RMSEs, (candidates,) each.
    """
    # Around the best setting so far, plus the last model's proposals: the search never leaves the best.
    d = radius * _design(len(params), candidates - len(steps), seed)
    logs = np.concatenate([centre + d, steps])
    scored = evaluate_settings(setup, [dict(zip(params, np.exp(row).tolist())) for row in logs])
    return logs, scored[objective].numpy(), scored["rmse"].numpy()


def _prepare(dataset: Dataset, cfg: MrclamConfig, objective: str) -> MrclamSetup:
    """:func:`~.mrclam.prepare_mrclam`; with ``objective="nll"`` a ValueError if no robot it runs
    sighted anything (a fit to nothing: the NLL is 0 at every setting)."""
    setup = prepare_mrclam(dataset, cfg)
    if objective == "nll" and not bool(setup.s_valid.any()):
        raise ValueError(f"{dataset.name}: no landmark sightings in the robots with odometry and ground "
                         "truth: nothing to fit the noise on by the innovation likelihood")
    return setup


def tune_mrclam(
    dataset: Dataset,
    cfg: MrclamConfig | None = None,
    *,
    params: Sequence[str] | None = None,
    objective: Literal["nll", "rmse"] = "nll",
    rounds: int = 4,
    factor: float = 3.0,
    candidates: int = 64,
    seed: int = 0,
    on_round: Callable[[TuneResult], None] | None = None,
) -> TuneResult:
    """Fit ``params`` on ``dataset`` (module docstring): a batched response-surface search in log space.

    Each round scores ``candidates`` settings in one batched filter run: the centre, each
    parameter alone times ``factor`` and divided by it, and scrambled Sobol points in the box
    ``[centre / factor, centre * factor]`` (in log space), and the last round's proposals. The
    centre is always the best setting scored so far; a full quadratic fitted to each round's
    scores (weighted toward the best) proposes the next round's extra candidates
    (:func:`_model_steps`), and the box narrows (:func:`_next_radius`: to at most 15 % while the
    search moves, halved when it does not). The answer is the best setting scored in any round.

    Args:
        dataset: an MRCLAM dataset (or a :func:`subset_dataset` of one).
        cfg: the starting point and everything not tuned (default: :class:`~.mrclam.MrclamConfig`).
        params: which :data:`PARAMETERS` to fit (each must start > 0; None:
            :func:`default_params`, those > 0 in ``cfg``).
        objective: ``"nll"`` (innovation likelihood, no ground truth used) or ``"rmse"``.
        rounds: search rounds (one batched filter run each).
        factor: the first round's box half-width, as a factor (> 1).
        candidates: settings per round (at least ``1 + 2 p``; a full quadratic needs
            ``(p + 1)(p + 2) / 2`` of them).
        seed: of the Sobol points.
        on_round: called after each round with the result so far (e.g. to write a checkpoint).

    Returns:
        :class:`TuneResult`.

    Raises:
        ValueError: a bad search setting, no usable robot, or (``objective="nll"``) no sighting.
    """
    cfg = cfg or MrclamConfig()
    params = default_params(cfg) if params is None else list(params)
    _check_search(params, objective, rounds, factor, candidates)
    p = len(params)
    t0 = time.perf_counter()
    setup = _prepare(dataset, cfg, objective)
    centre = np.log(_start_values(cfg, params))
    radius = math.log(factor)
    fit_ok = (p + 1) * (p + 2) // 2 <= candidates - 1
    if not fit_ok:
        logger.warning("tune: %d candidates cannot fit a quadratic in %d parameters; best-point search",
                       candidates, p)
    best_score = best_rmse = start_score = start_rmse = math.nan
    history: list[dict[str, Any]] = []
    evals, steps = 0, np.zeros((0, p))
    for r in range(rounds):
        logs, scores, rmses = _score_round(setup, params, objective, centre, radius, steps, candidates,
                                           seed + r)
        evals += len(logs)
        if r == 0:
            start_score, start_rmse, best_score = float(scores[0]), float(rmses[0]), float(scores[0])
        i = int(np.argmin(np.where(np.isfinite(scores), scores, np.inf)))
        if scores[i] <= best_score:
            centre, best_score, best_rmse = logs[i], float(scores[i]), float(rmses[i])
        history.append({"round": r, "factor": math.exp(radius), "best_score": best_score,
                        "best_rmse": best_rmse, "best": dict(zip(params, np.exp(centre).tolist()))})
        logger.info("tune round %d: best %s %.5f (rmse %.4f m) at %s", r, objective, best_score, best_rmse,
                    history[-1]["best"])
        radius = _next_radius(radius, moved=bool((centre != logs[0]).any()))
        steps = _model_steps(logs, scores, centre, radius, candidates - 1 - 2 * p) if fit_ok else steps
        values = dict(zip(params, np.exp(centre).tolist()))
        result = TuneResult(config=apply_values(cfg, values), values=values, objective=objective,
                            score=best_score, start_score=start_score, rmse=best_rmse, start_rmse=start_rmse,
                            history=history, evaluations=evals, seconds=time.perf_counter() - t0)
        if on_round is not None:
            on_round(result)
    return result


def apply_values(cfg: MrclamConfig, values: dict[str, float]) -> MrclamConfig:
    """``cfg`` with the :data:`PARAMETERS` ``values`` set (k_xy sets both k_x and k_y)."""
    _check_params(list(values))
    sections = {}
    for name, val in values.items():
        section, keys = PARAMETERS[name]
        sections.setdefault(section, {}).update({k: float(val) for k in keys})
    return dataclasses.replace(cfg, **{s: dataclasses.replace(getattr(cfg, s), **kv)
                                       for s, kv in sections.items()})
