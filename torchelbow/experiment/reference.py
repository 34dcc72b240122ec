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

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from torchelbow.control.csvtable import read_numeric_columns

__all__ = ["ReferenceCurveError", "AngleTorqueTable", "read_angle_torque_csv", "COLUMNS"]

#: the two columns every table must have
COLUMNS: tuple[str, str] = ("angle_deg", "torque_nm")


class ReferenceCurveError(ValueError):
    """A reference table that cannot be used (missing, binary, empty, non-numeric, too few points, ...)."""


@dataclass(frozen=True)
class AngleTorqueTable:
    """Points of a torque–angle table sorted by angle (stable): ``angle_deg`` (N,), ``torque_nm``
    (N,) float64; ``source`` the file it came from."""

    angle_deg: np.ndarray
    torque_nm: np.ndarray
    source: str


def read_angle_torque_csv(path: str | Path, *, min_points: int = 2) -> AngleTorqueTable:
    """Read an ``angle_deg,torque_nm`` table (see the module docstring for the format) with the
    package's one CSV reader (:func:`torchelbow.control.csvtable.read_numeric_columns`).

    Raises :class:`ReferenceCurveError` naming the file (and the line) for a missing or binary
    file, an empty file, a wrong header or separator, a non-numeric, NaN or infinite value, or
    fewer than ``min_points`` points.
    """
    cols = read_numeric_columns(path, COLUMNS, ReferenceCurveError, "reference file")
    angles, torques = cols[COLUMNS[0]], cols[COLUMNS[1]]
    if angles.size < min_points:
        raise ReferenceCurveError(f"{path}: needs at least {min_points} points, got {angles.size}")
    order = np.argsort(angles, kind="stable")
    return AngleTorqueTable(angles[order], torques[order], str(path))
