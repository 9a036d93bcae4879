"""WSN radio model: log-distance path loss with shadowing, simulated beacon reception, and the
slot grid of receptions turned into the reception events the centroid localizer counts.

Anchors at known positions broadcast beacons; each beacon slot is received or not according to a
log-distance path-loss model with log-normal shadowing, a receiver sensitivity and a packet-loss rate
(:class:`PathLoss`). :func:`simulate_beacons` draws one slot per anchor per time step;
:func:`events_from_rssi` flattens those slots into padded events ``(times, anchor, rssi, valid)``
for :func:`~ssavlad_torch.wsn.centroid.centroid_localize`.

Conventions: metres, seconds, dBm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from .._checks import as_tensor, check_shape

__all__ = ["PathLoss", "simulate_beacons", "events_from_rssi"]


@dataclass(frozen=True)
class PathLoss:
    """Log-distance path-loss model with shadowing:
    ``RSSI(d) = p0_dbm - 10 exponent log10(d / d0) + N(0, shadowing_db^2)``.

    A beacon is received when its RSSI reaches ``sensitivity_dbm`` and it is not lost (independently,
    with probability ``packet_loss``). Distances below ``d0`` are treated as ``d0`` (near field: the
    RSSI saturates at ``p0_dbm``).

    The defaults describe a low-power indoor radio (2.4 GHz, 0 dBm transmitter, walls and furniture):
    -45 dBm at 1 m, exponent 3, 4 dB shadowing, -72 dBm sensitivity, 5 % packet loss. The mean RSSI
    meets the sensitivity at ``d0 10^((p0 - sensitivity) / (10 exponent)) = 7.9 m``; reception
    probability is 0.94 at 4 m, 0.63 at 7 m and 0.22 at 10 m (see :meth:`connection_range`).

    Attributes:
        p0_dbm: mean RSSI at the reference distance ``d0`` (dBm).
        d0: reference distance (m).
        exponent: path-loss exponent (2 in free space, 2.5-4 indoors).
        shadowing_db: standard deviation of the log-normal shadowing (dB), i.i.d. per beacon.
        sensitivity_dbm: the weakest RSSI the receiver decodes (dBm).
        packet_loss: probability that a beacon above sensitivity is still lost (collisions, CRC).

    Example:
        >>> pl = PathLoss()
        >>> round(pl.connection_range(), 2)
        7.94
        >>> pl.reception_probability(torch.tensor([4.0, 7.0, 10.0]))
        tensor([0.9379, 0.6268, 0.2153])
    """

    p0_dbm: float = -45.0
    d0: float = 1.0
    exponent: float = 3.0
    shadowing_db: float = 4.0
    sensitivity_dbm: float = -72.0
    packet_loss: float = 0.05

    def __post_init__(self) -> None:
        if not self.d0 > 0:
            raise ValueError(f"PathLoss.d0: expected > 0, got {self.d0}")
        if not self.exponent > 0:
            raise ValueError(f"PathLoss.exponent: expected > 0, got {self.exponent}")
        if not self.shadowing_db >= 0:
            raise ValueError(f"PathLoss.shadowing_db: expected >= 0, got {self.shadowing_db}")
        if not 0.0 <= self.packet_loss < 1.0:
            raise ValueError(f"PathLoss.packet_loss: expected in [0, 1), got {self.packet_loss}")
        for name in ("p0_dbm", "sensitivity_dbm"):
            if not math.isfinite(getattr(self, name)):
                raise ValueError(f"PathLoss.{name}: expected a finite number, got {getattr(self, name)}")

    def mean_rssi(self, d: torch.Tensor) -> torch.Tensor:
        """Mean RSSI (dBm) at distance ``d`` (m), any shape."""
        d = torch.as_tensor(d)
        d = d.to(torch.promote_types(d.dtype, torch.float32))
        return self.p0_dbm - 10.0 * self.exponent * torch.log10(d.clamp_min(self.d0) / self.d0)

    def reception_probability(
        self, d: torch.Tensor, extra_loss_db: torch.Tensor | float = 0.0
    ) -> torch.Tensor:
        """Probability that one beacon sent from distance ``d`` (m) is received, any shape.

        ``(1 - packet_loss) * P(mean_rssi(d) - extra_loss_db + shadowing >= sensitivity)``.
        """
        margin = self.mean_rssi(d) - extra_loss_db - self.sensitivity_dbm
        if self.shadowing_db == 0:
            p = (margin >= 0).to(margin.dtype)
        else:
            p = torch.special.ndtr(margin / self.shadowing_db)
        return (1.0 - self.packet_loss) * p

    def connection_range(self) -> float:
        """Distance (m) where the mean RSSI equals the sensitivity (the median reception range
        without packet loss)."""
        return self.d0 * 10.0 ** ((self.p0_dbm - self.sensitivity_dbm) / (10.0 * self.exponent))


def simulate_beacons(
    anchors_xy: torch.Tensor,
    robot_xy: torch.Tensor,
    path_loss: PathLoss,
    *,
    generator: torch.Generator,
    extra_loss_db: torch.Tensor | None = None,
) -> torch.Tensor:
    """Simulate one beacon slot per anchor per time step and return the received RSSI.

    The caller picks the slot times (e.g. from the beacon rate); shadowing and packet loss are drawn
    i.i.d. per slot from ``generator`` (which fixes the device of the draws), so a seed gives the
    same receptions.

    Args:
        anchors_xy: anchor positions (A, 2), m.
        robot_xy: receiver positions at each slot (R, T, 2), m.
        path_loss: the channel model.
        generator: the random source (its device is used for the draws).
        extra_loss_db: additional attenuation per link (R, T, A) in dB, e.g. walls crossed.

    Returns:
        rssi (R, T, A) in dBm, NaN where the beacon was not received. Float dtype of ``robot_xy``
        (float64 for integer input), on ``robot_xy``'s device.
    """
    anchors_xy = as_tensor(anchors_xy, "anchors_xy")
    robot_xy = as_tensor(robot_xy, "robot_xy")
    sizes = check_shape(anchors_xy, "anchors_xy", ("A", 2))
    s2 = check_shape(robot_xy, "robot_xy", ("R", "T", 2))
    dtype = robot_xy.dtype if robot_xy.is_floating_point() else torch.float64
    dev = robot_xy.device
    robot_xy = robot_xy.to(dtype)
    anchors_xy = anchors_xy.to(device=dev, dtype=dtype)
    shape = (s2["R"], s2["T"], sizes["A"])
    d = torch.linalg.vector_norm(robot_xy[:, :, None, :] - anchors_xy[None, None], dim=-1)
    rssi = path_loss.mean_rssi(d)
    if extra_loss_db is not None:
        extra_loss_db = as_tensor(extra_loss_db, "extra_loss_db", dtype=dtype, device=dev)
        check_shape(extra_loss_db, "extra_loss_db", ("R", "T", "A"), **s2, A=sizes["A"])
        rssi = rssi - extra_loss_db
    gdev = generator.device
    shadow = torch.randn(shape, generator=generator, device=gdev, dtype=dtype).to(dev)
    lost = torch.rand(shape, generator=generator, device=gdev, dtype=dtype).to(dev) < path_loss.packet_loss
    rssi = rssi + path_loss.shadowing_db * shadow
    received = (rssi >= path_loss.sensitivity_dbm) & ~lost
    return torch.where(received, rssi, torch.full_like(rssi, float("nan")))


def events_from_rssi(
    slot_times: torch.Tensor, rssi: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Turn a slot grid of receptions (:func:`simulate_beacons`) into padded reception events.

    Args:
        slot_times: (R, T) time of each slot (s); the slots of all anchors share a time step.
        rssi: (R, T, A) dBm, NaN where not received.

    Returns:
        ``(times, anchor, rssi, valid)``, each (R, T*A): event times, anchor indices, RSSI and
        the validity mask (False where nothing was received), ready for
        :meth:`~ssavlad_torch.wsn.centroid.CentroidLocalizer.localize`.

    Example (one robot, two slots, two anchors; anchor 1 missed in the first slot):
        >>> nan = float("nan")
        >>> times, anchor, rssi, valid = events_from_rssi(
        ...     torch.tensor([[0.0, 1.0]]), torch.tensor([[[-60.0, nan], [-65.0, -70.0]]]))
        >>> times, anchor, valid
        (tensor([[0., 0., 1., 1.]]), tensor([[0, 1, 0, 1]]), tensor([[ True, False,  True,  True]]))
    """
    rssi = as_tensor(rssi, "rssi")
    s = check_shape(rssi, "rssi", ("R", "T", "A"))
    slot_times = as_tensor(slot_times, "slot_times", device=rssi.device)
    check_shape(slot_times, "slot_times", ("R", "T"), R=s["R"], T=s["T"])
    R, T, A = s["R"], s["T"], s["A"]
    times = slot_times[:, :, None].expand(R, T, A).reshape(R, T * A)
    anchor = torch.arange(A, device=rssi.device).expand(R, T, A).reshape(R, T * A)
    flat = rssi.reshape(R, T * A)
    return times, anchor, flat, ~torch.isnan(flat)
