r"""Image retrieval against a keyframe database, and the vision position fix it gives the EKF.

A :class:`KeyframeDatabase` holds the L2-normalised descriptors of the database traversal (VLAD,
RNN-VLAD or SSA-VLAD vectors) with the keyframes' poses. A query is matched by cosine similarity
(inner product of unit vectors): exactly, by a chunked matmul plus ``topk``, or through a faiss
``IndexFlatIP``, or approximately for large maps through a faiss IVF index
(:class:`~ssavlad_torch.index.IVFIndex`, ``backend="ivf"``).

**The vision fix.** From the top-k keyframes :math:`p_1..p_k` with similarities :math:`s_1 \ge .. \ge s_k`
the position estimate is a similarity-weighted mean with softmax weights of temperature :math:`\tau`,

.. math::  w_j = \frac{\exp((s_j - s_1)/\tau)}{\sum_i \exp((s_i - s_1)/\tau)}, \qquad
           \hat p = \sum_j w_j p_j ,

(:math:`\tau \to 0`: the top-1 pose; :math:`\tau \to \infty`: the plain mean of the top k). Its
covariance, used as the EKF's measurement covariance R, follows from reading the weights as a mixture:
the robot is at keyframe :math:`j` with probability :math:`w_j`, up to an isotropic spread
:math:`\sigma_0` (keyframe spacing plus pose jitter). The law of total variance gives

.. math::  R = \sum_j w_j (p_j - \hat p)(p_j - \hat p)^\top + \sigma_0^2 I .

When the top matches agree, R is about :math:`\sigma_0^2 I`; when they disagree (perceptual
aliasing: two similar-looking places), R grows along the line joining them, and the EKF's gate sees a
wide, honest measurement instead of a confident wrong one.

**Recall@k** counts a query as found at k when one of its top-k keyframes is correct: within a
metric threshold of the query's true position (:func:`correct_by_distance`), or within a frame
tolerance of a ground-truth correspondence (:func:`correct_by_frames`, for Corridor).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np
import torch

from ._checks import check_choice, check_shape

__all__ = [
    "KeyframeDatabase",
    "VisionFix",
    "correct_by_distance",
    "correct_by_frames",
    "recall_at_k",
    "calibrate_fix_scale",
]


@dataclass
class VisionFix:
    """Vision position fixes for Q queries.

    Attributes:
        xy: (Q, 2) similarity-weighted mean position of the top-k keyframes.
        cov: (Q, 2, 2) its covariance (mixture spread + sigma0^2 I), usable as the EKF's R.
        index: (Q, k) database indices of the top-k keyframes, best first.
        similarity: (Q, k) their cosine similarities.
        weights: (Q, k) the softmax weights.
        valid: (Q,) False where the query descriptor is zero (an image without features): no fix.
    """

    xy: torch.Tensor
    cov: torch.Tensor
    index: torch.Tensor
    similarity: torch.Tensor
    weights: torch.Tensor
    valid: torch.Tensor


class KeyframeDatabase:
    """Database descriptors with keyframe poses, searched by cosine similarity.

    Args:
        descriptors: (M, F) database image descriptors (L2-normalised; zero rows never match).
        poses: (M, 2) positions or (M, 3) poses (x, y, theta); ``None`` if only search is needed.
        backend: ``"exact"`` (chunked matmul + topk, any device), ``"faiss"`` (``IndexFlatIP``, CPU)
            or ``"ivf"`` (approximate: :class:`~ssavlad_torch.index.IVFIndex`, CPU, for 1e6+
            keyframes; recall against exact search in docs/benchmarks.md).
        chunk: queries per matmul chunk (bounds memory at ``chunk * M`` similarities).
        nlist, nprobe: the ``"ivf"`` index's cells and cells scanned per query.

    Example::

        >>> import torch
        >>> db = KeyframeDatabase(torch.eye(3), torch.tensor([[0.0, 0, 0], [1, 0, 0], [2, 0, 0]]))
        >>> fix = db.localize(torch.tensor([[0.0, 1.0, 0.5]]), k=2, sigma0=0.5)
        >>> fix.index.tolist(), [round(v, 3) for v in fix.xy[0].tolist()], bool(fix.valid[0])
        ([[1, 2]], [1.0, 0.0], True)
    """

    def __init__(
        self,
        descriptors: torch.Tensor,
        poses: torch.Tensor | np.ndarray | None = None,
        *,
        backend: Literal["exact", "faiss", "ivf"] = "exact",
        chunk: int = 4096,
        nlist: int | None = None,
        nprobe: int = 16,
    ) -> None:
        check_choice(backend, "backend", ("exact", "faiss", "ivf"))
        d = torch.as_tensor(descriptors)
        sizes = check_shape(d, "descriptors", ("M", "F"))
        if not bool(torch.isfinite(d).all()):
            raise ValueError("descriptors: hold NaN or inf")
        self.descriptors = d
        self.poses = None
        if poses is not None:
            p = torch.as_tensor(poses, dtype=torch.float64, device=d.device)
            if p.ndim != 2 or p.shape[0] != sizes["M"] or p.shape[1] not in (2, 3):
                raise ValueError(f"poses: expected shape (M={sizes['M']}, 2 or 3), got {tuple(p.shape)}")
            self.poses = p
        self.backend, self.chunk = backend, int(chunk)
        self._index = None
        if backend == "faiss":
            import faiss  # only this backend needs it

            self._index = faiss.IndexFlatIP(sizes["F"])
            self._index.add(np.ascontiguousarray(d.detach().cpu().numpy(), dtype=np.float32))
        elif backend == "ivf":
            from .index import IVFIndex

            self._index = IVFIndex(d, nlist=nlist, nprobe=nprobe)

    def __len__(self) -> int:
        return int(self.descriptors.shape[0])

    def __repr__(self) -> str:
        return f"KeyframeDatabase(M={len(self)}, F={self.descriptors.shape[1]}, backend={self.backend!r})"

    @torch.no_grad()
    def search(self, queries: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-k database entries of each query by inner product.

        Args:
            queries: (Q, F) descriptors, finite (a NaN or inf is a ``ValueError`` naming the
                query); k: ``1 <= k <= M``.

        Returns:
            similarity (Q, k) descending and index (Q, k) int64.
        """
        q = torch.as_tensor(queries)
        check_shape(q, "queries", ("Q", "F"), F=self.descriptors.shape[1])
        bad = ~torch.isfinite(q).all(1)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            raise ValueError(f"queries: query {i} holds NaN or inf "
                             f"({int(bad.sum())} of {q.shape[0]} queries)")
        if not 1 <= k <= len(self):
            raise ValueError(f"k: expected 1 <= k <= M={len(self)}, got {k}")
        if self.backend == "ivf":
            s, i = self._index.search(q, k)  # -1: fewer than k in the scanned cells; never matches
            s = torch.where(i < 0, -math.inf, s)
            return s.to(q.device, q.dtype), i.clamp_min(0).to(q.device)
        if self._index is not None:
            s, i = self._index.search(np.ascontiguousarray(q.detach().cpu().numpy(), dtype=np.float32), k)
            return torch.from_numpy(s).to(q.device, q.dtype), torch.from_numpy(i).to(q.device)
        db = self.descriptors.to(device=q.device, dtype=q.dtype)
        sims, idx = [], []
        for s0 in range(0, q.shape[0], self.chunk):
            s, i = (q[s0 : s0 + self.chunk] @ db.T).topk(k, dim=1)
            sims.append(s)
            idx.append(i)
        if not sims:
            return q.new_zeros(0, k), torch.zeros(0, k, dtype=torch.long, device=q.device)
        return torch.cat(sims), torch.cat(idx)

    @torch.no_grad()
    def localize(
        self, queries: torch.Tensor, *, k: int = 5, temperature: float = 0.02, sigma0: float = 0.5
    ) -> VisionFix:
        """Vision position fixes (see the module docstring for the derivation).

        Args:
            queries: (Q, F) query descriptors.
            k: keyframes averaged; temperature: softmax temperature tau of the weights (in units of
                cosine similarity); sigma0: isotropic spread (m) added to the covariance.

        Returns:
            A :class:`VisionFix`; positions and covariances in float64.
        """
        if self.poses is None:
            raise ValueError("localize: this database has no keyframe poses")
        if not temperature > 0 or not sigma0 >= 0:
            raise ValueError(f"temperature must be > 0 and sigma0 >= 0, got {temperature}, {sigma0}")
        q = torch.as_tensor(queries)
        sim, idx = self.search(q, k)
        return self.fix_from(sim, idx, q.abs().sum(1) > 0, temperature=temperature, sigma0=sigma0)

    def fix_from(self, sim: torch.Tensor, idx: torch.Tensor, valid: torch.Tensor, *, temperature: float,
                 sigma0: float) -> VisionFix:
        """The fix of :meth:`localize` from given candidates: ``sim``, ``idx`` (Q, k), best first;
        ``valid`` (Q,) bool (used by :mod:`~ssavlad_torch.retrieval_gate` on gated candidates)."""
        s = sim.to(torch.float64)
        w = torch.softmax((s - s[:, :1]) / temperature, dim=1)  # (Q, k)
        p = self.poses[:, :2].to(sim.device)[idx]  # (Q, k, 2)
        mean = (w.unsqueeze(-1) * p).sum(1)
        r = p - mean.unsqueeze(1)
        cov = torch.einsum("qk,qki,qkj->qij", w, r, r)
        cov = cov + (sigma0**2) * torch.eye(2, dtype=cov.dtype, device=cov.device)
        return VisionFix(mean, cov, idx, sim, w, valid)


def correct_by_distance(
    index: torch.Tensor,
    db_xy: torch.Tensor | np.ndarray,
    query_xy: torch.Tensor | np.ndarray,
    threshold: float,
) -> torch.Tensor:
    """(Q, k) bool: is the j-th retrieved keyframe within ``threshold`` metres of the query?

    index (Q, k), db_xy (M, 2), query_xy (Q, 2).
    """
    dbp = torch.as_tensor(db_xy, dtype=torch.float64)[:, :2]
    qp = torch.as_tensor(query_xy, dtype=torch.float64)[:, :2]
    check_shape(index, "index", ("Q", "k"), Q=qp.shape[0])
    return (dbp[index.cpu()] - qp.unsqueeze(1)).norm(dim=-1) <= threshold


def correct_by_frames(
    index: torch.Tensor, correspondences: Sequence[Sequence[int]], tolerance: int = 0
) -> torch.Tensor:
    """(Q, k) bool: is the j-th retrieved keyframe within ``tolerance`` frames of a ground-truth match?

    ``correspondences[q]`` lists the database frames that show query q's place (Corridor's
    ground truth); an empty list means no correct answer exists.
    """
    Q, k = index.shape
    if len(correspondences) != Q:
        raise ValueError(f"correspondences: expected {Q} lists (one per query), got {len(correspondences)}")
    M = int(index.max()) + 1 + tolerance if index.numel() else 1
    M = max(M, max((max(c) for c in correspondences if len(c)), default=0) + tolerance + 1)
    ok = torch.zeros(Q, M, dtype=torch.bool)  # ok[q, m]: frame m is an acceptable answer for q
    for q, refs in enumerate(correspondences):  # ground-truth lists are ragged: one row each
        for r in refs:
            ok[q, max(0, r - tolerance) : r + tolerance + 1] = True
    return ok.gather(1, index.cpu())


def recall_at_k(correct: torch.Tensor, ks: Sequence[int] = (1, 5)) -> dict[int, float]:
    """Recall@k from a (Q, K) correctness matrix (best match first): the fraction of queries with a
    correct answer among their first k retrievals."""
    if correct.ndim != 2:
        raise ValueError(f"correct: expected shape (Q, k), got {tuple(correct.shape)}")
    out = {}
    for k in ks:
        if not 1 <= k <= correct.shape[1]:
            raise ValueError(f"ks: {k} is outside 1..{correct.shape[1]} retrieved")
        out[int(k)] = float(correct[:, :k].any(1).double().mean()) if correct.shape[0] else float("nan")
    return out


def calibrate_fix_scale(db: KeyframeDatabase, runs: Sequence[tuple[torch.Tensor, torch.Tensor]], *,
                        k: int = 5, temperature: float = 0.02, sigma0: float = 0.5) -> float:
    """The factor on the retrieval covariance of :meth:`KeyframeDatabase.localize` that makes the
    fixes consistent, from calibration runs with known positions.

    The median NIS of the fixes over the median of chi-square(2), ``2 ln 2`` (robust: the EKF's gate
    handles the outliers), times the errors' integrated autocorrelation time
    (:func:`~ssavlad_torch.wsn.correlation_time`, weighted by run length): correlated fixes carry
    less information than their number.

    Args:
        db: the keyframe database (with poses).
        runs: per calibration run, its query descriptors (Q, F) and true positions (Q, 2).
        k, temperature, sigma0: as :meth:`KeyframeDatabase.localize`.

    Returns:
        The factor (>= 1e-3 times the autocorrelation time).
    """
    from .wsn import correlation_time

    if not runs:
        raise ValueError("calibrate_fix_scale: no calibration runs")
    nis, taus = [], []
    for vecs, true_xy in runs:
        fix = db.localize(vecs, k=k, temperature=temperature, sigma0=sigma0)
        ok = fix.valid
        e = (fix.xy - torch.as_tensor(true_xy, dtype=fix.xy.dtype)[:, :2])[ok]
        nis.append(torch.einsum("qi,qi->q", e, torch.linalg.solve(fix.cov[ok], e.unsqueeze(-1)).squeeze(-1)))
        taus.append((correlation_time(e), len(e)))
    med = float(torch.cat(nis).median()) / (2 * math.log(2))  # median of chi2(2) = 2 ln 2
    tau = sum(t * m for t, m in taus) / sum(m for _, m in taus)
    return max(med, 1e-3) * tau
