"""THE reader of reference torque–angle tables (``angle_deg,torque_nm`` CSV files).

One reader for every table a user or the package supplies: reference reflex-torque curves for
fitting (:func:`torchelbow.experiment.fitting.load_reference_csv`), the shipped McPherson et al.
2019 curve (:func:`torchelbow.experiment.analysis.load_mcpherson_reference`) and the app.

Format: a header line naming the columns ``angle_deg`` and ``torque_nm`` (other columns are
ignored), one point per line, ``,`` between fields and ``.`` as the decimal point; lines starting
with ``#`` and blank lines are skipped; points in any order (returned sorted by angle). Angles are
clinical elbow angles (180° = extended), torques N·m, positive opposing extension.

Files written by spreadsheets: a UTF-8 byte-order mark is accepted; a file separated by ``;`` or
tabs, or with decimal commas, is refused with the file's name and how to re-export it; a file
that is not UTF-8 text (e.g. an ``.xlsx`` workbook) is refused with the file's name.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ReferenceCurveError", "AngleTorqueTable", "read_angle_torque_csv", "COLUMNS"]

#: the two columns every table must have
COLUMNS: tuple[str, str] = ("angle_deg", "torque_nm")
_FIX = ("save it as CSV (UTF-8) with ',' between fields, '.' as the decimal point and the header "
        "'angle_deg,torque_nm'")


class ReferenceCurveError(ValueError):
    """A reference table that cannot be used (missing, binary, empty, non-numeric, too few points, ...)."""


@dataclass(frozen=True)
class AngleTorqueTable:
    """Points of a torque–angle table sorted by angle (stable): ``angle_deg`` (N,), ``torque_nm``
    (N,) float64; ``source`` the file it came from."""

    angle_deg: np.ndarray
    torque_nm: np.ndarray
    source: str


def _text(path: Path) -> str:
    data = path.read_bytes()
    if b"\x00" in data:
        raise ReferenceCurveError(f"{path}: not a text file (it contains NUL bytes; a spreadsheet workbook?): {_FIX}")
    try:
        return data.decode("utf-8-sig")  # accepts (and drops) a byte-order mark
    except UnicodeDecodeError as exc:
        raise ReferenceCurveError(f"{path}: not UTF-8 text (undecodable byte at offset {exc.start}): {_FIX}") from None


def read_angle_torque_csv(path: str | Path, *, min_points: int = 2) -> AngleTorqueTable:
    """Read an ``angle_deg,torque_nm`` table (see the module docstring for the format).

    Raises :class:`ReferenceCurveError` naming the file (and the line) for a missing or binary
    file, an empty file, a wrong header or separator, a non-numeric, NaN or infinite value, or
    fewer than ``min_points`` points.
    """
    path = Path(path)
    if not path.is_file():
        raise ReferenceCurveError(f"reference file not found: {path}")
    lines = [(n, ln) for n, ln in enumerate(_text(path).splitlines(), start=1)
             if ln.strip() and not ln.lstrip().startswith("#")]
    if not lines:
        raise ReferenceCurveError(f"{path}: the file is empty (no header, no data)")
    rows = list(csv.reader(ln for _, ln in lines))
    header = [c.strip() for c in rows[0]]
    if not set(COLUMNS) <= set(header):
        first = lines[0][1]
        for sep, name in ((";", "semicolons"), ("\t", "tabs")):
            if sep in first and "," not in first:
                raise ReferenceCurveError(f"{path}: the fields are separated by {name} (a spreadsheet export with "
                                          f"decimal commas?), found header {first.strip()!r}: {_FIX}")
        raise ReferenceCurveError(f"{path}: expected header 'angle_deg,torque_nm', found {header}")
    ia, it = header.index(COLUMNS[0]), header.index(COLUMNS[1])
    angles, torques = [], []
    for (line_no, line), row in zip(lines[1:], rows[1:]):
        if len(row) != len(header):
            hint = (" (decimal commas? use '.' as the decimal point)" if len(row) > len(header) else "")
            raise ReferenceCurveError(f"{path}: line {line_no} has {len(row)} fields for the {len(header)} columns "
                                      f"{header}{hint}: {line.strip()!r}")
        try:
            a, t = float(row[ia]), float(row[it])
        except ValueError:
            hint = " (decimal commas? use '.' as the decimal point)" if "," in row[ia] + row[it] else ""
            raise ReferenceCurveError(f"{path}: line {line_no} is not numeric{hint}: {line.strip()!r}") from None
        if not (math.isfinite(a) and math.isfinite(t)):
            raise ReferenceCurveError(f"{path}: line {line_no} contains NaN or inf: {line.strip()!r}")
        angles.append(a)
        torques.append(t)
    if len(angles) < min_points:
        raise ReferenceCurveError(f"{path}: needs at least {min_points} points, got {len(angles)}")
    order = np.argsort(angles, kind="stable")
    return AngleTorqueTable(np.asarray(angles, dtype=np.float64)[order],
                            np.asarray(torques, dtype=np.float64)[order], str(path))
