"""The MuJoCo reference path of torchelbow and the cross-checks and benchmarks against it."""

from validate.mujoco_path import MujocoElbow

__all__ = ["MujocoElbow"]
