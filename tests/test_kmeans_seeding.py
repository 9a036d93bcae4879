"""k-means seeding against plain loops with the same random draws: greedy k-means++'s trial rule
(weighted and not) and k-means||'s D^2 sampling rounds and weights; centers are distinct data points."""

from __future__ import annotations

import math

import pytest
import torch

from ssavlad_torch.codebook import train_codebook
from ssavlad_torch.kmeans_seeding import _candidates, _mix, counter_uniforms, kmeans_parallel, kmeans_plusplus


def _d2(a: list[float], b: list[float]) -> float:
    return sum((u - v) ** 2 for u, v in zip(a, b))


def _greedy_loop(x: torch.Tensor, k: int, gen: torch.Generator, trials: int,
                 w: list[float] | None) -> list[int]:
    """Greedy k-means++ point by point, drawing from ``gen`` exactly as the batched version does."""
    pts, n = x.tolist(), x.shape[0]
    wt = w or [1.0] * n
    first = int(torch.randint(n, (1,), generator=gen)) if w is None else int(
        torch.multinomial(torch.tensor(w, dtype=x.dtype), 1, generator=gen))
    chosen, closest = [first], [_d2(p, pts[first]) for p in pts]
    for _ in range(1, k):
        p = torch.tensor([c * v for c, v in zip(closest, wt)], dtype=x.dtype)
        cand = torch.multinomial(p / p.sum(), trials, replacement=True, generator=gen).tolist()
        pots = [sum(v * min(c, _d2(q, pts[j])) for q, c, v in zip(pts, closest, wt)) for j in cand]
        best = cand[min(range(trials), key=lambda t: pots[t])]
        chosen.append(best)
        closest = [min(c, _d2(q, pts[best])) for q, c in zip(pts, closest)]
    return chosen


@pytest.mark.parametrize("weighted", [False, True])
def test_greedy_kmeans_plusplus_equals_a_loop_with_the_same_draws(weighted: bool) -> None:
    g = torch.Generator().manual_seed(0)
    x = torch.randint(0, 20, (40, 3), generator=g).to(torch.float64)  # exact squared distances
    w = torch.randint(1, 5, (40,), generator=g).to(torch.float64).tolist() if weighted else None
    got = kmeans_plusplus(x, 6, generator=torch.Generator().manual_seed(3), n_trials=3,
                          weights=None if w is None else torch.tensor(w, dtype=torch.float64))
    want = _greedy_loop(x, 6, torch.Generator().manual_seed(3), 3, w)
    assert torch.equal(got, x[want])


def test_kmeans_parallel_rounds_equal_a_loop_with_the_same_draws() -> None:
    x = torch.randn(60, 3, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    k, seed, rounds, ell = 4, 9, 3, 1.5
    cands, w = _candidates(x, k, seed, rounds, ell, None, 1 << 22, _local())
    pts = x.tolist()
    g0 = int(torch.randint(60, (1,), generator=torch.Generator().manual_seed(_mix(seed, "first", 0))))
    ref = [pts[g0]]
    for r in range(rounds):
        d2 = [min(_d2(p, c) for c in ref) for p in pts]
        phi = sum(d2)
        u = counter_uniforms(seed, f"round{r}", 0, 60).tolist()
        ref += [p for p, ui, di in zip(pts, u, d2) if ui < min(1.0, ell * k * di / phi)]  # D^2 sampling
    assert cands.tolist() == ref
    nearest = [min(range(len(ref)), key=lambda j: _d2(p, ref[j])) for p in pts]
    assert w.tolist() == [float(nearest.count(j)) for j in range(len(ref))]
    assert len(ref) > k  # the rounds oversample


def _local():
    from ssavlad_torch.distributed.comm import LOCAL

    return LOCAL


def test_seedings_give_distinct_data_points_and_a_good_start() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.randn(3000, 8, generator=g) + 8 * torch.randint(0, 12, (3000, 1), generator=g).float()
    rows = {tuple(r) for r in x.tolist()}
    for c in (kmeans_plusplus(x, 12, generator=torch.Generator().manual_seed(0)),
              kmeans_parallel(x, 12, seed=0), kmeans_parallel(x, 12, seed=0, max_points=500)):
        got = {tuple(r) for r in c.tolist()}
        assert len(got) == 12 and got <= rows
    a = train_codebook(x, 12, seed=0, init="k-means||").stats["objective"]
    b = train_codebook(x, 12, seed=0, init="k-means++").stats["objective"]
    assert a <= 1.02 * b
    # the pool is a Bernoulli subsample of about max_points points
    keep = counter_uniforms(0, "pool", 0, 3000) < 500 / 3000
    assert abs(int(keep.sum()) - 500) < 4 * math.sqrt(500)


def test_kmeans_parallel_with_fewer_distinct_points_than_k_repeats() -> None:
    x = torch.tensor([[0.0, 0.0], [1.0, 1.0]]).repeat(5, 1)
    c = kmeans_parallel(x, 4, seed=0)
    assert c.shape == (4, 2) and {tuple(r) for r in c.tolist()} == {(0.0, 0.0), (1.0, 1.0)}
    with pytest.raises(ValueError, match="k=20 centers need at least k points"):
        kmeans_parallel(x, 20)
