"""Typed containers passed between the plant, controllers and rollouts.

All tensors are batch-first. ``M`` = number of muscles, ``U`` = number of actuators (MuJoCo's
``ctrl`` vector, in the model's actuator order: for the MyoSuite elbow ``Exo`` then the six
muscles). Torques are joint torques in N·m, positive in the direction of increasing ``q``
(flexion) — the MuJoCo convention; the *resistance* torque of docs/physics.md §1 is reported by the
protocol and analysis modules, which say so.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

__all__ = ["PlantState", "Observation"]


class PlantState(NamedTuple):
    """State of the elbow plant.

    q: (B,) joint angle, rad (0 = full extension). qdot: (B,) rad/s. act: (B, M) muscle activation.
    """

    q: torch.Tensor
    qdot: torch.Tensor
    act: torch.Tensor


class Observation(NamedTuple):
    """Everything the plant computes at a state before a control is applied (MuJoCo's ``mj_forward``
    quantities that do not depend on the control), plus the time.

    time: (B,) s, float64 whatever the plant's dtype (one clock, step × timestep, for every run:
    a float32 clock puts a ramp's end that falls on the step grid one step off).
    q, qdot: (B,). act: (B, M).
    muscle_length: (B, M) actuator (= gear × tendon) length, m.
    muscle_velocity: (B, M) lengthening velocity, m/s (positive = lengthening).
    muscle_moment: (B, M) moment arm dL/dq, m/rad.
    muscle_force: (B, M) MuJoCo ``actuator_force`` of the muscles, N (negative = pulling).
    muscle_torque: (B, M) joint torque of each muscle = moment × force, N·m.
    passive_torque: (B,) joint spring + gravity torque, N·m (damping excluded: it is implicit).
    """

    time: torch.Tensor
    q: torch.Tensor
    qdot: torch.Tensor
    act: torch.Tensor
    muscle_length: torch.Tensor
    muscle_velocity: torch.Tensor
    muscle_moment: torch.Tensor
    muscle_force: torch.Tensor
    muscle_torque: torch.Tensor
    passive_torque: torch.Tensor
