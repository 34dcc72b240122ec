"""The simulator contract shared by the torch plant and the MuJoCo backend.

A :class:`Simulator` steps the elbow from an initial :class:`~torchelbow.sim.state.PlantState` under a
closed-loop controller (or open-loop controls) and returns a :class:`~torchelbow.sim.rollout.Record`;
both implementations use one clock (``torchelbow.conventions.step_time_s``), the same controller
code and the same record, so a stretch run on either is comparable step for step.

* :class:`TorchSimulator` — the torch :class:`~torchelbow.sim.plant.ElbowPlant` through
  :func:`~torchelbow.sim.rollout.rollout` (differentiable, batched, any dtype/device, ``compile``).
* :class:`~torchelbow.backends.mujoco.MujocoElbow` — MuJoCo's own ``mj_step`` (float64, CPU).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any, Protocol, runtime_checkable

import torch

from torchelbow.sim.compiled import compile_mode
from torchelbow.sim.rollout import Record, rollout
from torchelbow.sim.state import PlantState

__all__ = ["Simulator", "TorchSimulator", "ProgressCallback"]

#: ``progress(steps_done, n_steps)``, called after each chunk of steps and at the end.
ProgressCallback = Callable[[int, int], None]


@runtime_checkable
class Simulator(Protocol):
    """What the stretch experiment needs of a simulator.

    Attributes: ``name`` (``"torch"``, ``"mujoco"``, …), ``model`` (the parsed
    :class:`~torchelbow.model.mjcf.ElbowModel`), ``timestep`` (s), ``dtype``, ``device``,
    ``n_muscles``, ``n_actuators``, ``q_range`` (rad).
    """

    name: str
    timestep: float
    dtype: torch.dtype
    device: torch.device
    n_muscles: int
    n_actuators: int

    def rollout(self, initial_state: PlantState, controls: torch.Tensor | None = None, *,
                controller: Any = None, n_steps: int | None = None, start_time: float = 0.0,
                record: Sequence[str] | None = None, progress: ProgressCallback | None = None) -> Record: ...


class TorchSimulator:
    """The torch plant as a :class:`Simulator`: :func:`~torchelbow.sim.rollout.rollout` with this
    simulator's ``compile`` (``False``, ``True``/``"step"``, ``"scan"`` or ``"aot"``), ``checkpoint_every``,
    ``aot_fallback`` and ``aot_build`` settings (see there)."""

    name = "torch"

    def __init__(self, plant, *, compile: bool | str = False, checkpoint_every: int | None = None,
                 aot_fallback: bool = True, aot_build: bool = True):
        self.plant = plant
        compile_mode(compile)  # a bad value fails here, naming the allowed ones
        self.compile = compile
        self.checkpoint_every = checkpoint_every
        self.aot_fallback = bool(aot_fallback)
        self.aot_build = bool(aot_build)
        self.model = plant.model
        self.timestep = float(plant.timestep)
        self.dtype = plant.dtype
        self.device = plant.device
        self.n_muscles = plant.n_muscles
        self.n_actuators = plant.n_actuators
        self.q_range = plant.q_range

    def rollout(self, initial_state: PlantState, controls: torch.Tensor | None = None, *,
                controller: Any = None, n_steps: int | None = None, start_time: float = 0.0,
                record: Sequence[str] | None = None, progress: ProgressCallback | None = None) -> Record:
        extra = {} if progress is None else {"progress": progress}
        return rollout(self.plant, initial_state, controls, controller=controller, n_steps=n_steps,
                       start_time=start_time, compile=self.compile, checkpoint_every=self.checkpoint_every,
                       record=record, aot_fallback=self.aot_fallback, aot_build=self.aot_build, **extra)
