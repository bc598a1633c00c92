"""Point tables (CSV) for calibration objects: one row per point, optional header row."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from octojax.errors import InputError

_MISSING = {"", "NA", "N/A", "#N/A"}  # cells of a point not seen (R, Excel); nan reads as float


def read_points_csv(path: str | Path, ncols: int) -> np.ndarray:
    """Read an (N, ncols) float table; comma or whitespace separated; a non-numeric first row
    (after any ``#`` lines) is a header and skipped; ``#`` lines are comments; a blank row (but
    for trailing ones), blank cells, ``nan`` or ``NA`` / ``N/A`` (R's, Excel's) mark missing
    points (kept as NaN)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: file not found.")
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()  # -sig: Excel's BOM
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read the file as UTF-8 text ({e}).") from None
    while lines and not lines[-1].strip():
        lines.pop()
    rows = []
    first = True  # the first row but for comments: it may be a header
    for i, line in enumerate(lines):
        line = line.strip()
        if line.startswith("#") and not line.upper().startswith("#N/A"):  # Excel's missing
            continue
        may_be_header, first = first, False
        if not line:
            rows.append([np.nan] * ncols)
            continue
        cells = [c.strip() for c in (line.split(",") if "," in line else line.split())]
        try:
            vals = [np.nan if c.upper() in _MISSING else float(c) for c in cells]
        except ValueError:
            if may_be_header:
                continue  # header
            raise InputError(f"{path}, line {i + 1}: not a number in {line!r}.") from None
        if len(vals) != ncols:
            raise InputError(
                f"{path}, line {i + 1}: expected {ncols} columns, found {len(vals)}."
            )
        rows.append(vals)
    if not rows:
        raise InputError(f"{path}: no points found.")
    return np.asarray(rows, dtype=np.float64)


def write_points_csv(path: str | Path, points: np.ndarray, header: list[str]) -> Path:
    """Write an (N, D) table with a header row."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.asarray(points), delimiter=",", header=",".join(header), comments="",
               fmt="%.10g", encoding="utf-8")
    return path
