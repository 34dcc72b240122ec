"""torchelbow: a batched, differentiable PyTorch simulator of the MyoSuite elbow (6 Hill-type
muscles, MuJoCo's muscle model) stretched by a rehabilitation robot.

The layers, bottom to top (each imports only those below it; ``tests/test_architecture.py``
enforces it): :mod:`~torchelbow.conventions` → :mod:`~torchelbow.model` (MJCF parsing) →
:mod:`~torchelbow.sim` (state, geometry, muscles, plant, rollout) → :mod:`~torchelbow.backends`
(MuJoCo) and :mod:`~torchelbow.control` (trajectories, robot, reflex laws) →
:mod:`~torchelbow.experiment` (protocol, analysis, fitting) → :mod:`~torchelbow.app` (CLI, outputs,
figures). The names below are the stable public API.
"""

from torchelbow.backends.mujoco import MujocoElbow
from torchelbow.control.reflex import (
    EquationReflex,
    ReflexConfig,
    ReflexLoop,
    ReflexNormalizers,
    ReflexParams,
    derive_normalizers,
    spasticity_preset,
)
from torchelbow.control.robot import PositionController, RobotGains, TorqueProfile, pulse_train
from torchelbow.control.trajectory import MinimumJerk, RampAndHold, RecordedTrajectory, Trajectory, TrajectoryError
from torchelbow.experiment.analysis import StretchAnalysis, analyze
from torchelbow.experiment.fitting import FitConfig, FitResult, ReferenceCurve, fit_reflex, load_reference_csv
from torchelbow.experiment.protocol import (
    PAPER_VELOCITIES_DEG_S,
    StretchProtocol,
    StretchResult,
    Trial,
    grid_trials,
    paper_trials,
    run_stretch,
)
from torchelbow.model.mjcf import ElbowModel, ModelError
from torchelbow.sim.load import load_model
from torchelbow.sim.plant import ElbowPlant, StepResult
from torchelbow.sim.rollout import Controller, LimitWarning, Record, rollout
from torchelbow.sim.state import Observation, PlantState

__all__ = [
    "Controller",
    "ElbowModel",
    "ElbowPlant",
    "EquationReflex",
    "FitConfig",
    "FitResult",
    "LimitWarning",
    "MinimumJerk",
    "ModelError",
    "MujocoElbow",
    "Observation",
    "PAPER_VELOCITIES_DEG_S",
    "PlantState",
    "PositionController",
    "RampAndHold",
    "Record",
    "RecordedTrajectory",
    "ReferenceCurve",
    "ReflexConfig",
    "ReflexLoop",
    "ReflexNormalizers",
    "ReflexParams",
    "RobotGains",
    "StepResult",
    "StretchAnalysis",
    "StretchProtocol",
    "StretchResult",
    "TorqueProfile",
    "Trajectory",
    "TrajectoryError",
    "Trial",
    "analyze",
    "derive_normalizers",
    "fit_reflex",
    "grid_trials",
    "load_model",
    "load_reference_csv",
    "paper_trials",
    "pulse_train",
    "rollout",
    "run_stretch",
    "spasticity_preset",
]
__version__ = "0.1.0"
