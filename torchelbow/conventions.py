"""Conventions every layer shares, each defined once (docs/physics.md §1).

* Angles: the joint coordinate ``q`` (rad, 0 = full extension) and the clinical elbow angle
  ``θ = 180° − degrees(q)`` (180° = extended).
* Time: a run of ``duration_s`` on a grid of step ``h`` has ``n_steps(duration_s, h)`` samples,
  sample ``k`` at ``k · h`` (the same clock on the torch plant and the MuJoCo backend).
* ``MJ_MINVAL``: MuJoCo's ``mjMINVAL``, used where MuJoCo uses it.
"""

from __future__ import annotations

import math

import torch

__all__ = ["MJ_MINVAL", "clinical_deg_to_joint_rad", "joint_rad_to_clinical_deg", "clinical_velocity_deg_s",
           "n_steps", "step_time_s"]

MJ_MINVAL = 1e-15  # MuJoCo's mjMINVAL

#: A grid end within this fraction of a step of a sample counts as that sample (float round-off).
_GRID_ROUND_OFF = 1e-9


def clinical_deg_to_joint_rad(theta_deg):
    """Clinical elbow angle (deg, 180 = extended) → joint coordinate ``q`` (rad). Floats or tensors."""
    if isinstance(theta_deg, torch.Tensor):
        return torch.deg2rad(180.0 - theta_deg)
    return math.radians(180.0 - theta_deg)


def joint_rad_to_clinical_deg(q_rad):
    """Joint coordinate ``q`` (rad) → clinical elbow angle (deg, 180 = extended). Floats or tensors."""
    if isinstance(q_rad, torch.Tensor):
        return 180.0 - torch.rad2deg(q_rad)
    return 180.0 - math.degrees(q_rad)


def clinical_velocity_deg_s(qdot_rad_s):
    """Joint velocity (rad/s) → velocity of the clinical angle (deg/s, + = extension)."""
    if isinstance(qdot_rad_s, torch.Tensor):
        return -torch.rad2deg(qdot_rad_s)
    return -math.degrees(qdot_rad_s)


def n_steps(duration_s, timestep_s: float):
    """Samples of a run covering ``[0, duration_s]`` on a grid of step ``timestep_s``:
    ``ceil(duration / h) + 1`` (round-off below 1e-9 of a step ignored). Floats → int, tensors → long."""
    if isinstance(duration_s, torch.Tensor):
        return torch.ceil(duration_s / timestep_s - _GRID_ROUND_OFF).long() + 1
    return math.ceil(duration_s / timestep_s - _GRID_ROUND_OFF) + 1


def step_time_s(k, timestep_s: float):
    """Time of sample ``k``: ``k · h`` (never accumulated, so both backends share one clock)."""
    return k * timestep_s
