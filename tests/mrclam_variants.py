"""Other MRCLAM-format recordings built from Dataset6 for the robustness tests: fewer robots, a shorter
run, LF line ends, header-only files, landmarks never sighted (all in a temporary folder)."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

KINDS = ("Odometry", "Measurement", "Groundtruth")


def _is_data(line: bytes) -> bool:
    return bool(line.strip()) and not line.lstrip().startswith(b"#")


def short_mrclam(src: Path, dst: Path, robots: Sequence[int] = (1, 2), seconds: float = 40.0,
                 keep: Callable[[int, str, bytes], bool] | None = None) -> Path:
    """``dst``: ``src``'s Barcodes and landmarks, and the robots ``robots`` cut to their first
    ``seconds`` s (headers and CRLF line ends kept). ``keep(robot, kind, line)``: which data lines to
    keep besides the time cut (default: all)."""
    dst.mkdir(parents=True)
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat"):
        (dst / name).write_bytes((src / name).read_bytes())
    t0 = None
    for i in robots:
        for kind in KINDS:
            lines = (src / f"Robot{i}_{kind}.dat").read_bytes().split(b"\n")
            if t0 is None:
                t0 = float(next(ln for ln in lines if _is_data(ln)).split()[0])
            out = [ln for ln in lines if not _is_data(ln) or (
                float(ln.split()[0]) < t0 + seconds and (keep is None or keep(i, kind, ln)))]
            (dst / f"Robot{i}_{kind}.dat").write_bytes(b"\n".join(out))
    return dst


def header_only(path: Path) -> None:
    """Keep only the ``#`` header lines of ``path`` (a robot that logged nothing of that kind)."""
    lines = path.read_bytes().split(b"\n")
    path.write_bytes(b"\n".join(ln for ln in lines if ln.lstrip().startswith(b"#")) + b"\n")


def barcodes(src: Path) -> dict[int, int]:
    """``Barcodes.dat``: subject -> barcode."""
    out = {}
    for ln in (src / "Barcodes.dat").read_bytes().split(b"\n"):
        if _is_data(ln):
            s, c = ln.split()
            out[int(s)] = int(c)
    return out
