"""Writing the validation and benchmark results (shared by every ``python -m validate ...`` command)."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["write_json"]


def write_json(path: str | Path, result: object) -> Path:
    """Write ``result`` as indented JSON (numpy/torch scalars as floats) to ``path``, creating its folder."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=2, default=float) + "\n")
    return path
