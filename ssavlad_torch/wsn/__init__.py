"""Wireless sensor network (WSN): a position fix from the anchor nodes the robot hears.

Anchor nodes at known positions ``p_a`` (A, 2) broadcast beacons. The robot counts the beacons it
received from each anchor in a sliding window ``(t - window, t]``; an anchor with at least
``threshold`` of them is *connected* (``c_a = 1``). The fix is the centroid of the connected anchors,
Eq. 7 of the paper:

.. math::  \\hat p(t) = \\frac{\\sum_a w_a c_a(t) p_a}{\\sum_a w_a c_a(t)}

with ``w_a = 1`` (Eq. 7 as published) or, as options, the window count or
``10^(mean RSSI / rssi_scale_db)``. With fewer than ``min_anchors`` connected anchors there is no fix
(masked), never a wild one. The fix always lies in the convex hull of the connected anchors, so it
is pulled towards the middle of the connected set (biased near walls and corners).

What the fix's covariance means for the EKF: the filter treats each fix as ``p + v`` with white
noise ``v ~ N(0, R)``. Centroid errors are neither zero-mean nor white: the connected set changes
only when the robot crosses a reception boundary, so consecutive fixes repeat nearly the same error.
Fed every step at the errors' plain covariance, the EKF would count one error many times and become
over-confident. :func:`calibrate_fix_covariance` therefore sets ``R = tau * cov``: the errors'
covariance (:func:`fix_covariance`) times their integrated autocorrelation time in samples
(:func:`correlation_time`), so ``n`` correlated fixes carry the weight of ``n / tau`` independent ones.

Modules, one job each:

- :mod:`.radio`: the radio channel (:class:`PathLoss`), simulated reception
  (:func:`simulate_beacons`) and reception events (:func:`events_from_rssi`).
- :mod:`.centroid`: connectivity over the window and Eq. 7's (weighted) centroid
  (:func:`centroid_localize`, :class:`CentroidLocalizer`, :class:`CentroidFix`).
- :mod:`.calibration`: fix error statistics and the EKF's ``R`` (:func:`fix_covariance`,
  :func:`correlation_time`, :func:`calibrate_fix_covariance`).
- real radio recordings, batched over fixes: :mod:`.rss_window` (windowed RSS per anchor),
  :mod:`.rss_centroid` (RSS connectivity, Eq. 7, weighted centroid), :mod:`.pathloss_fit`,
  :mod:`.multilateration` (LM, least squares or Huber), :mod:`.rss_grid` (the RSS-likelihood
  posterior on a grid over the area), :mod:`.fingerprint`, :mod:`.track_filter` (Kalman tracking of
  fixes: random walk, constant velocity, motion along a measured heading),
  :mod:`.range_model` (range-only observation).

Example (two anchors 4 m apart, both heard in the window: the fix is their midpoint):

>>> import torch
>>> loc = CentroidLocalizer(torch.tensor([[0., 0.], [4., 0.]]), window=1.0, threshold=1)
>>> loc.localize(torch.tensor([[0.5, 0.6]]), torch.tensor([[0, 1]]), torch.tensor([[1.0]])).xy
tensor([[[2., 0.]]])
"""

from .calibration import calibrate_fix_covariance, correlation_time, fix_covariance
from .centroid import CentroidFix, CentroidLocalizer, centroid_localize
from .radio import PathLoss, events_from_rssi, simulate_beacons

__all__ = [
    "PathLoss",
    "simulate_beacons",
    "events_from_rssi",
    "CentroidFix",
    "CentroidLocalizer",
    "centroid_localize",
    "fix_covariance",
    "correlation_time",
    "calibrate_fix_covariance",
]
