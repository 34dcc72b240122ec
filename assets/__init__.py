"""Data shipped with torchelbow: the project's MJCF model and reference curves.

Installed as the package ``torchelbow.assets`` (see ``pyproject.toml``); each file's
provenance is written in its header and in ``assets/PROVENANCE.md``.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

DEFAULT_MODEL_FILE = "myoelbow_1dof6muscles_1dofexo.xml"
MCPHERSON_REFLEX_TORQUE_FILE = "mcpherson2019_reflex_torque.csv"


def asset_path(name: str) -> Path:
    """Absolute path of a shipped asset file (raises ``FileNotFoundError`` if absent)."""
    path = Path(str(resources.files(__name__) / name))
    if not path.is_file():
        raise FileNotFoundError(f"torchelbow asset {name!r} not found at {path}")
    return path


def default_model_path() -> Path:
    """Path of the project's own MyoSuite-elbow MJCF (the default model everywhere)."""
    return asset_path(DEFAULT_MODEL_FILE)
