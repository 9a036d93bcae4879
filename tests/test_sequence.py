"""SeqSLAM-style sequence matching (ssavlad_torch.sequence) against a plain loop and known answers."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ssavlad_torch.sequence import normalize_rows, sequence_scores


def _loop(s: np.ndarray, L: int, offsets: range, velocities) -> np.ndarray:
    """The reference loop: for every (t, j, v), the mean along the line of the terms inside the
    query range, 0 for terms off the map."""
    Q, M = s.shape
    out = np.full((Q, M), -np.inf)
    for v in velocities:
        for t in range(Q):
            for j in range(M):
                vals = [s[t - lag, j - round(v * lag)] if 0 <= j - round(v * lag) < M else 0.0
                        for lag in offsets if 0 <= t - lag < Q]
                out[t, j] = max(out[t, j], np.mean(vals) if vals else 0.0)
    return out


def _known(Q: int = 60, M: int = 80, shift: int = 7, seed: int = 0) -> torch.Tensor:
    """Noise with query t's true match at map frame t + shift, a little above the noise."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(Q, M, generator=g, dtype=torch.float64)
    s[torch.arange(Q), torch.arange(Q) + shift] += 1.6
    return s


def test_sequence_scores_equal_the_loop() -> None:
    s = _known(12, 20)
    n = normalize_rows(s).numpy()
    for mode, offs in (("causal", range(0, 4)), ("lag", range(-2, 2))):
        ref = _loop(n, 4, offs, (0.8, 1.0, 1.25))
        got = sequence_scores(s, 4, mode, velocities=(0.8, 1.0, 1.25)).numpy()
        np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-12)


def test_sequences_find_the_known_answer_single_frames_do_not() -> None:
    s = _known()
    truth = torch.arange(60) + 7
    single = float((sequence_scores(s, 1).argmax(1) == truth).double().mean())
    causal = (sequence_scores(s, 10, "causal").argmax(1) == truth).double()
    lag = float((sequence_scores(s, 10, "lag").argmax(1) == truth).double().mean())
    assert single < 0.5 and float(causal[9:].mean()) > 0.95 and lag > 0.95, (single, causal.mean(), lag)


def test_causal_uses_no_future_query_and_lag_only_its_look_ahead() -> None:
    s = _known()
    t = 30
    later = s.clone()
    later[t + 1:] = torch.randn(later[t + 1:].shape, dtype=torch.float64)
    causal_s, causal_l = sequence_scores(s, 10, "causal"), sequence_scores(later, 10, "causal")
    assert torch.equal(causal_s[: t + 1], causal_l[: t + 1])
    lag_s, lag_l = sequence_scores(s, 10, "lag"), sequence_scores(later, 10, "lag")
    assert torch.equal(lag_s[: t - 4], lag_l[: t - 4]) and not torch.equal(lag_s[t - 4], lag_l[t - 4])
    with pytest.raises(ValueError, match="mode"):
        sequence_scores(s, 3, "future")
    with pytest.raises(ValueError, match=r"sim: expected shape \(Q, M\)"):
        sequence_scores(s[0], 3)
