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
from torchelbow.backends.simulator import Simulator, TorchSimulator
from torchelbow.control.reflex import (
    ConditionedReflexLaw,
    EquationReflex,
    ReflexConfig,
    ReflexLoop,
    ReflexNormalizers,
    ReflexLaw,
    ReflexParams,
    derive_normalizers,
    memoryless,
    spasticity_preset,
)
from torchelbow.control.robot import PassiveCompensation, PositionController, RobotGains, TorqueProfile, pulse_train
from torchelbow.control.trajectory import (
    MinimumJerk,
    RampAndHold,
    RecordedTrajectory,
    SmoothRampAndHold,
    Trajectory,
    TrajectoryError,
)
from torchelbow.experiment.analysis import StretchAnalysis, analyze, reflex_torque, reflex_torque_terms
from torchelbow.experiment.fitting import FitConfig, FitResult, ReferenceCurve, StretchLoss, fit_reflex, load_reference_csv
from torchelbow.experiment.reference import read_angle_torque_csv
from torchelbow.experiment.protocol import (
    PAPER_VELOCITIES_DEG_S,
    StretchProtocol,
    StretchResult,
    Trial,
    calibrate_passive_compensation,
    grid_trials,
    paper_trials,
    protocol_profile,
    run_stretch,
    validate_stretch,
)
from torchelbow.model.mjcf import ElbowModel, ModelError
from torchelbow.sim.load import load_model
from torchelbow.sim.plant import ElbowPlant, StepResult
from torchelbow.sim.rollout import (AotBuildMissing, AotFallbackWarning, AotUnavailable, Controller, LimitWarning,
                                    Record, rollout)
from torchelbow.sim.state import Observation, PlantState

__all__ = [
    "analyze",
    "AotBuildMissing",
    "AotFallbackWarning",
    "AotUnavailable",
    "calibrate_passive_compensation",
    "ConditionedReflexLaw",
    "Controller",
    "derive_normalizers",
    "ElbowModel",
    "ElbowPlant",
    "EquationReflex",
    "fit_reflex",
    "FitConfig",
    "FitResult",
    "grid_trials",
    "LimitWarning",
    "load_model",
    "load_reference_csv",
    "memoryless",
    "MinimumJerk",
    "ModelError",
    "MujocoElbow",
    "Observation",
    "paper_trials",
    "PAPER_VELOCITIES_DEG_S",
    "PassiveCompensation",
    "PlantState",
    "PositionController",
    "protocol_profile",
    "pulse_train",
    "RampAndHold",
    "read_angle_torque_csv",
    "Record",
    "RecordedTrajectory",
    "ReferenceCurve",
    "reflex_torque",
    "reflex_torque_terms",
    "ReflexConfig",
    "ReflexLaw",
    "ReflexLoop",
    "ReflexNormalizers",
    "ReflexParams",
    "RobotGains",
    "rollout",
    "run_stretch",
    "Simulator",
    "SmoothRampAndHold",
    "spasticity_preset",
    "StepResult",
    "StretchAnalysis",
    "StretchLoss",
    "StretchProtocol",
    "StretchResult",
    "TorchSimulator",
    "TorqueProfile",
    "Trajectory",
    "TrajectoryError",
    "Trial",
    "validate_stretch",
]
__version__ = "0.1.0"
