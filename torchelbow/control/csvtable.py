"""The control layer's reader of small numeric CSV tables (recorded trajectories, passive-torque
calibrations): a header row naming the columns, ``#`` comment lines, one number per cell.

Spreadsheet exports are accepted as far as they are unambiguous: a UTF-8 byte-order mark is
skipped; semicolon-separated or decimal-comma files are refused with a hint on how to save them.
Every error names the file.
"""

from __future__ import annotations

import csv
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["read_numeric_columns"]


def read_numeric_columns(path: str | Path, columns: Sequence[str], error: type[Exception] = ValueError,
                         what: str = "file") -> dict[str, np.ndarray]:
    """The named ``columns`` of the CSV at ``path`` as float64 arrays (other columns are ignored).

    Raises ``error`` (naming the file, and the line for a bad row) if the file is missing, not text,
    lacks a column, or holds a cell that is not a number.
    """
    path = Path(path)
    header_hint = ",".join(columns)
    if not path.is_file():
        raise error(f"{what} not found: {path}")
    try:
        text = path.read_bytes().decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not a text CSV file (not UTF-8: {exc.reason} at byte {exc.start}); expected a "
                    f"header '{header_hint}'") from None
    lines = [(n, line) for n, line in enumerate(text.splitlines(), start=1)
             if line.strip() and not line.lstrip().startswith("#")]
    if not lines:
        raise error(f"{path}: no header and no rows; expected a header '{header_hint}'")
    (_, header_line), rows = lines[0], lines[1:]
    header = [c.strip() for c in next(csv.reader([header_line]))]
    missing = sorted(set(columns) - set(header))
    if missing:
        hint = ""
        if ";" in header_line:
            hint = " (the file looks semicolon-separated: save it comma-separated, with '.' as the decimal point)"
        raise error(f"{path}: missing column(s) {missing}; found {header}; expected a header '{header_hint}'{hint}")
    index = {name: header.index(name) for name in columns}
    values: dict[str, list[float]] = {name: [] for name in columns}
    for n, line in rows:
        cells = next(csv.reader([line]))
        row = dict(zip(header, (c.strip() for c in cells)))
        if len(cells) != len(header):  # e.g. "80,0,5": a decimal comma would otherwise be read as 0
            hint = " (decimal commas? use '.' as the decimal point)" if len(cells) > len(header) else ""
            raise error(f"{path}: row {n} is not numeric: {len(cells)} cells for the {len(header)} columns "
                        f"{header}: {line.strip()!r}{hint}")
        try:
            for name, i in index.items():
                values[name].append(float(cells[i]))
        except ValueError:
            raise error(f"{path}: row {n} is not numeric: {row}") from None
    return {name: np.asarray(v, dtype=np.float64) for name, v in values.items()}
