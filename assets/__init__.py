"""Data shipped with torchelbow: the project's MJCF model, reference curves and the robot's
recorded stretch trajectories.

Installed as the package ``torchelbow.assets`` (see ``pyproject.toml``); each file's
provenance is written in its header and in ``assets/PROVENANCE.md``.
"""

from __future__ import annotations

import math
from importlib import resources
from pathlib import Path

DEFAULT_MODEL_FILE = "myoelbow_1dof6muscles_1dofexo.xml"
MCPHERSON_REFLEX_TORQUE_FILE = "mcpherson2019_reflex_torque.csv"
ROBOT_TRAJECTORY_DIR = "robot_trajectories"

#: The stretch velocities (deg/s) of which a recorded robot trajectory is shipped, one file each
#: (``robot_trajectories/stretch_<v>_deg_s.csv``): the reference trajectories the published
#: SpasticMyoElbow experiments replayed.
RECORDED_VELOCITIES_DEG_S: tuple[float, ...] = (10.0, 20.0, 30.0, 40.0, 50.0, 60.0, 70.0, 80.0, 90.0)


def asset_path(name: str) -> Path:
    """Absolute path of a shipped asset file (raises ``FileNotFoundError`` if absent)."""
    path = Path(str(resources.files(__name__) / name))
    if not path.is_file():
        raise FileNotFoundError(f"torchelbow asset {name!r} not found at {path}")
    return path


def default_model_path() -> Path:
    """Path of the project's own MyoSuite-elbow MJCF (the default model everywhere)."""
    return asset_path(DEFAULT_MODEL_FILE)


def robot_trajectory_file(velocity_deg_s: float) -> str:
    """The asset name of the recorded trajectory of ``velocity_deg_s`` (one of
    :data:`RECORDED_VELOCITIES_DEG_S`); ``ValueError`` naming the available velocities otherwise."""
    v = float(velocity_deg_s)
    if not (math.isfinite(v) and v in RECORDED_VELOCITIES_DEG_S):
        available = ", ".join(f"{x:g}" for x in RECORDED_VELOCITIES_DEG_S)
        raise ValueError(f"no recorded robot trajectory for {velocity_deg_s!r} deg/s; recordings exist for "
                         f"{available} deg/s")
    return f"{ROBOT_TRAJECTORY_DIR}/stretch_{v:g}_deg_s.csv"


def robot_trajectory_path(velocity_deg_s: float) -> Path:
    """Path of the recorded robot trajectory of the stretch at ``velocity_deg_s`` (columns ``time_s``,
    ``angle_deg``, ``torque_nm``; load it with ``RecordedTrajectory.from_csv``). ``ValueError`` naming
    the available velocities (:data:`RECORDED_VELOCITIES_DEG_S`) if there is none."""
    return asset_path(robot_trajectory_file(velocity_deg_s))
