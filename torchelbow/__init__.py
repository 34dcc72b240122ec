"""torchelbow: a batched, differentiable PyTorch simulator of the MyoSuite elbow (6 Hill-type
muscles, MuJoCo's muscle model) stretched by a rehabilitation robot."""

from torchelbow.model import ElbowModel, ModelError, load_model
from torchelbow.plant import ElbowPlant, StepResult
from torchelbow.rollout import Controller, LimitWarning, Record, rollout
from torchelbow.state import Observation, PlantState

__all__ = [
    "Controller",
    "ElbowModel",
    "ElbowPlant",
    "LimitWarning",
    "ModelError",
    "Observation",
    "PlantState",
    "Record",
    "StepResult",
    "load_model",
    "rollout",
]
__version__ = "0.1.0"
