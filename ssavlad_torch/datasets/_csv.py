"""Dataset CSV tables: strict reading and writing for the dataset files; every parse error names
the file, the line and the column.

A table is a header line of column names followed by one row per line. Blank lines and lines whose
first character is ``#`` are skipped (comments, for hand-written files). Fields are stripped of
surrounding spaces. An unknown column is an error (it is usually a typo), and so is a missing
required one.
"""

from __future__ import annotations

import csv
import io
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .._io import atomic_write_text

__all__ = ["DatasetFormatError", "Col", "Table", "read_table", "write_table", "format_float", "image_paths"]


class DatasetFormatError(ValueError):
    """A dataset file is malformed. The message names the file, and the line and column where known."""


def where(path: Path, line: int | None = None, col: int | None = None, name: str | None = None) -> str:
    """``path:line N, column C ('name')`` for error messages (1-based line and column)."""
    s = str(path)
    if line is not None:
        s += f": line {line}"
    if col is not None:
        s += f", column {col}" + (f" ({name!r})" if name else "")
    return s


@dataclass(frozen=True)
class Col:
    """One column of a table.

    Attributes:
        name: the header name.
        kind: ``"float"`` (finite number), ``"float?"`` (a number, or empty / ``nan`` for unknown:
            NaN), ``"int"`` or ``"str"`` (non-empty unless ``default`` is given).
        required: whether the header must have it; an absent optional column takes ``default``.
        default: the value of an absent optional column (and of empty ``str`` cells).
    """

    name: str
    kind: str
    required: bool = True
    default: Any = None


@dataclass
class Table:
    """A parsed table: ``columns[name]`` is an (N,) float64 / int64 array or a list of str, and
    ``lines[i]`` the 1-based line number of row ``i`` (for later error messages)."""

    path: Path
    columns: dict[str, Any]
    lines: np.ndarray
    header: list[str]

    def __len__(self) -> int:
        return len(self.lines)

    def has(self, name: str) -> bool:
        """Whether the file's header has column ``name``."""
        return name in self.header

    def where(self, row: int, name: str | None = None) -> str:
        """The location of row ``row`` (and of column ``name``) for an error message."""
        if name is not None and name in self.header:
            return where(self.path, int(self.lines[row]), self.header.index(name) + 1, name)
        return where(self.path, int(self.lines[row]))


def read_table(path: str | Path, cols: Sequence[Col]) -> Table:
    """Read a CSV table with the given columns.

    Raises:
        FileNotFoundError: the file does not exist (the message names it).
        DatasetFormatError: a malformed header, a row with the wrong number of fields, a cell that
            does not parse (message: ``path: line N, column C ('name'): ...``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: file not found")
    try:
        text = path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as e:
        raise DatasetFormatError(f"{path}: not UTF-8 text ({e})") from None
    reader = csv.reader(io.StringIO(text, newline=""), skipinitialspace=True)
    header: list[str] | None = None
    header_line = 0
    rows: list[list[str]] = []
    lines: list[int] = []
    try:
        for rec in reader:
            if not rec or (len(rec) == 1 and not rec[0].strip()) or rec[0].lstrip().startswith("#"):
                continue
            rec = [f.strip() for f in rec]
            if header is None:
                header, header_line = rec, reader.line_num
                continue
            if len(rec) != len(header):
                raise DatasetFormatError(
                    f"{where(path, reader.line_num)}: expected {len(header)} fields "
                    f"({', '.join(header)}), got {len(rec)}"
                )
            rows.append(rec)
            lines.append(reader.line_num)
    except csv.Error as e:
        raise DatasetFormatError(f"{where(path, reader.line_num)}: {e}") from None
    if header is None:
        header = ", ".join(c.name for c in cols)
        raise DatasetFormatError(f"{path}: empty file (expected a header line: {header})")
    known = {c.name for c in cols}
    for j, name in enumerate(header):
        if name not in known:
            raise DatasetFormatError(
                f"{where(path, header_line, j + 1)}: unknown column {name!r} "
                f"(expected: {', '.join(c.name for c in cols)})"
            )
        if header.index(name) != j:
            raise DatasetFormatError(f"{where(path, header_line, j + 1)}: column {name!r} appears twice")
    missing = [c.name for c in cols if c.required and c.name not in header]
    if missing:
        raise DatasetFormatError(
            f"{where(path, header_line)}: missing column(s) {', '.join(missing)} in the header"
        )
    out: dict[str, Any] = {}
    n = len(rows)
    for c in cols:
        if c.name not in header:
            if c.kind.startswith("float"):
                out[c.name] = np.full(n, np.nan if c.default is None else float(c.default))
            elif c.kind == "int":
                out[c.name] = np.full(n, -1 if c.default is None else int(c.default), dtype=np.int64)
            else:
                out[c.name] = [c.default] * n
            continue
        j = header.index(c.name)
        cells = [r[j] for r in rows]
        out[c.name] = _parse_column(cells, c, lambda i, j=j, c=c: where(path, lines[i], j + 1, c.name))
    return Table(path=path, columns=out, lines=np.asarray(lines, dtype=np.int64), header=header)


def _parse_column(cells: list[str], c: Col, loc: Any) -> Any:
    if c.kind == "str":
        res = []
        for i, s in enumerate(cells):
            if not s:
                if c.default is None:
                    raise DatasetFormatError(f"{loc(i)}: empty value")
                s = c.default
            res.append(s)
        return res
    if c.kind == "int":
        try:
            return np.array([int(s) for s in cells], dtype=np.int64)
        except ValueError:
            i = next(i for i, s in enumerate(cells) if not _is_int(s))  # name the offending cell
            raise DatasetFormatError(f"{loc(i)}: expected an integer, got {cells[i]!r}") from None
    if c.kind not in ("float", "float?"):
        raise ValueError(f"Col {c.name}: unknown kind {c.kind!r}")
    optional = c.kind == "float?"
    vals = np.empty(len(cells))
    for i, s in enumerate(cells):
        if not s and optional:
            vals[i] = np.nan
            continue
        try:
            v = float(s)
        except ValueError:
            raise DatasetFormatError(
                f"{loc(i)}: expected a number{' or an empty field' if optional else ''}, got {s!r}"
            ) from None
        if math.isinf(v) or (math.isnan(v) and not optional):
            raise DatasetFormatError(f"{loc(i)}: expected a finite number, got {s!r}")
        vals[i] = v
    return vals


def format_float(v: float) -> str:
    """Shortest text that reads back to the same float64; NaN is the empty field."""
    v = float(v)
    if math.isnan(v):
        return ""
    return repr(v)


def write_table(path: str | Path, header: Sequence[str], columns: Sequence[Sequence[Any]]) -> None:
    """Write a table atomically. Floats are written exactly (shortest round-trip form), NaN as an
    empty field; the output depends only on the values (byte-identical for identical input)."""
    n = len(columns[0]) if columns else 0
    if any(len(c) != n for c in columns):
        raise ValueError(f"write_table {path}: columns differ in length: {[len(c) for c in columns]}")
    conv = []
    for c in columns:
        if isinstance(c, np.ndarray) and c.dtype.kind == "f":
            conv.append([format_float(v) for v in c.tolist()])
        elif isinstance(c, np.ndarray):
            conv.append([str(v) for v in c.tolist()])
        else:
            conv.append([format_float(v) if isinstance(v, float) else str(v) for v in c])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(zip(*conv))
    atomic_write_text(path, buf.getvalue())


def _is_int(s: str) -> bool:
    try:
        int(s)
    except ValueError:
        return False
    return True


def image_paths(
    table: Table, folder: str | os.PathLike, column: str = "image", *, check: bool = True
) -> list[str]:
    """The image files a table's ``column`` names, relative ones resolved against ``folder``; with
    ``check``, a missing file is a :class:`FileNotFoundError` naming the table's file, line and column."""
    out = []
    for i, name in enumerate(table.columns[column]):
        full = Path(name) if os.path.isabs(name) else Path(folder) / name
        if check and not full.is_file():
            raise FileNotFoundError(f"{table.where(i, column)}: image file not found: {full}")
        out.append(str(full))
    return out
