"""THE reader of the package's numeric CSV tables — recorded trajectories (``time_s,angle_deg``),
passive-torque calibrations and reference torque–angle curves (``angle_deg,torque_nm``, through
:func:`torchelbow.experiment.reference.read_angle_torque_csv`): a header line naming the columns
(others are ignored), ``#`` comment lines and blank lines skipped, one finite number per cell,
``,`` between fields and ``.`` as the decimal point.

Spreadsheet exports are accepted as far as they are unambiguous: a UTF-8 byte-order mark is
skipped; a file separated by ``;`` or tabs, with decimal commas, or that is not UTF-8 text (an
``.xlsx`` workbook) is refused with the file's name and how to re-export it. Every error names the
file (and the line of a bad row). It lives in the control layer, the lowest that reads tables.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["read_numeric_columns"]

_DECIMAL_COMMA = " (decimal commas? use '.' as the decimal point)"


def read_numeric_columns(path: str | Path, columns: Sequence[str], error: type[Exception] = ValueError,
                         what: str = "file") -> dict[str, np.ndarray]:
    """The named ``columns`` of the CSV at ``path`` as float64 arrays in file order.

    Raises ``error`` naming the file (and the line for a bad row) if the file is missing, not UTF-8
    text, empty, lacks a column (with a hint for ``;``/tab separators), or holds a row with the
    wrong number of fields, a cell that is not a number, or NaN / inf.
    """
    path = Path(path)
    header_hint = ",".join(columns)
    fix = f"save it as CSV (UTF-8) with ',' between fields, '.' as the decimal point and the header '{header_hint}'"
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    data = path.read_bytes()
    if b"\x00" in data:
        raise error(f"{path}: not a text file (it contains NUL bytes; a spreadsheet workbook?): {fix}")
    try:
        text = data.decode("utf-8-sig")  # accepts (and drops) a byte-order mark
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text (undecodable byte at offset {exc.start}): {fix}") from None
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise error(f"{path}: the file is empty (no header, no data); expected a header '{header_hint}'")
    (_, header_line), rows = lines[0], lines[1:]
    header = [c.strip() for c in next(csv.reader([header_line]))]
    missing = sorted(set(columns) - set(header))
    if missing:
        for sep, name in ((";", "semicolons"), ("\t", "tabs")):
            if sep in header_line and "," not in header_line:
                raise error(f"{path}: the fields are separated by {name} (a spreadsheet export with decimal "
                            f"commas?), found header {header_line.strip()!r}: {fix}")
        raise error(f"{path}: missing column(s) {missing}; found {header}; expected header '{header_hint}'")
    index = [header.index(name) for name in columns]
    values: list[list[float]] = [[] for _ in columns]
    for n, line in rows:
        cells = next(csv.reader([line]))
        if len(cells) != len(header):  # e.g. "80,0,5": a decimal comma would otherwise be read as 0
            hint = _DECIMAL_COMMA if len(cells) > len(header) else ""
            raise error(f"{path}: line {n} has {len(cells)} fields for the {len(header)} columns {header}{hint}: "
                        f"{line.strip()!r}")
        try:
            row = [float(cells[i]) for i in index]
        except ValueError:
            hint = _DECIMAL_COMMA if any("," in cells[i] for i in index) else ""
            raise error(f"{path}: line {n} is not numeric{hint}: {line.strip()!r}") from None
        if not all(math.isfinite(v) for v in row):
            raise error(f"{path}: line {n} contains NaN or inf: {line.strip()!r}")
        for column, v in zip(values, row):
            column.append(v)
    return {name: np.asarray(v, dtype=np.float64) for name, v in zip(columns, values)}
