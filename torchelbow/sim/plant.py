"""The differentiable elbow plant: MuJoCo's forward dynamics and Euler step, batched in torch.

One step (E1–E4), in MuJoCo's order: path geometry at ``q`` → muscle force from the current
activation → control clamped to ``ctrlrange`` → activation rate → joint torque → implicit-damping
Euler update of ``qdot``, then ``q`` with the new ``qdot``, then ``act``.
"""

from __future__ import annotations

import copy
from typing import NamedTuple

import numpy as np
import torch

from torchelbow.conventions import MJ_MINVAL, check_dtype
from torchelbow.model.mjcf import ElbowModel
from torchelbow.sim.load import load_model
from torchelbow.sim.muscle import (ActivationConstants, MuscleConstants, activation_constants, activation_rate_from,
                                   muscle_constants, muscle_force_from)
from torchelbow.sim.paths import MusclePaths
from torchelbow.sim.state import Observation, PlantState

__all__ = ["ElbowPlant", "StepResult", "check_state", "check_ctrl", "gather_ctrl"]


class StepResult(NamedTuple):
    """What one step produced: the next state and the quantities at the step's start.

    ctrl: (B, U) control after MuJoCo's ``ctrlrange`` clamp. actuator_force: (B, U) MuJoCo's
    ``actuator_force`` (muscles negative when pulling; motors ``gain × ctrl``).
    motor_torque: (B,) joint torque of the motors (the robot), N·m. joint_torque: (B,) all joint
    torques except damping (E4's ``tau_other``). qacc: (B,) the acceleration the Euler step used.
    """

    next_state: PlantState
    observation: Observation
    ctrl: torch.Tensor
    actuator_force: torch.Tensor
    motor_torque: torch.Tensor
    joint_torque: torch.Tensor
    qacc: torch.Tensor


def check_state(state: PlantState, *, n_muscles: int, dtype: torch.dtype, device: torch.device,
                q_range: tuple[float, float] | None) -> None:
    """Validate a batch of plant states; every error names the field.

    Raises:
        TypeError: ``state`` is not a :class:`PlantState`, a field is not a tensor, or has another
            dtype/device than ``dtype``/``device``.
        ValueError: wrong shapes (``q``, ``qdot``: (B,) with B >= 1; ``act``: (B, n_muscles)),
            NaN/inf, or ``q`` outside ``q_range`` (``None``: no range).
    """
    if not isinstance(state, PlantState):
        raise TypeError(f"state must be a PlantState, got {type(state).__name__}")
    for name in PlantState._fields:
        x = getattr(state, name)
        if not isinstance(x, torch.Tensor):
            raise TypeError(f"state.{name} must be a torch.Tensor, got {type(x).__name__}")
    if state.q.ndim != 1 or state.q.shape[0] < 1:
        raise ValueError(f"state.q must have shape (batch,) with batch >= 1, got {tuple(state.q.shape)}")
    B = state.q.shape[0]
    expected = {"q": (B,), "qdot": (B,), "act": (B, n_muscles)}
    for name, shape in expected.items():
        x = getattr(state, name)
        if tuple(x.shape) != shape:
            dims = "(batch, n_muscles)" if name == "act" else "(batch,)"
            raise ValueError(f"state.{name} must have shape {dims} = {shape}, got {tuple(x.shape)}")
        if x.dtype != dtype or x.device != torch.device(device):
            raise TypeError(f"state.{name} is {x.dtype} on {x.device}; the plant is {dtype} on {device}")
        if not bool(torch.isfinite(x).all()):
            raise ValueError(f"state.{name} contains NaN or inf")
    if q_range is not None:
        lo, hi = q_range
        outside = (state.q < lo) | (state.q > hi)
        if bool(outside.any()):
            raise ValueError(f"state.q must lie in the joint range [{lo}, {hi}] rad; got {state.q[outside].tolist()[:5]}")


def check_ctrl(ctrl: torch.Tensor, batch: int, *, n_actuators: int, dtype: torch.dtype, device: torch.device,
               name: str = "ctrl", actuator_names: tuple[str, ...] | None = None) -> None:
    """Validate a control tensor shaped (batch, ..., n_actuators); errors name it ``name``.

    Raises:
        TypeError: not a tensor, or another dtype/device than ``dtype``/``device``.
        ValueError: wrong shape, or NaN/inf.
    """
    if not isinstance(ctrl, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(ctrl).__name__}")
    if ctrl.ndim < 2 or ctrl.shape[0] != batch or ctrl.shape[-1] != n_actuators:
        order = f" in actuator order {list(actuator_names)}" if actuator_names else ""
        raise ValueError(f"{name} must have shape (batch={batch}, ..., n_actuators={n_actuators}){order}, "
                         f"got {tuple(ctrl.shape)}")
    if ctrl.dtype != dtype or ctrl.device != torch.device(device):
        raise TypeError(f"{name} is {ctrl.dtype} on {ctrl.device}; the plant is {dtype} on {device}")
    if not bool(torch.isfinite(ctrl).all()):
        raise ValueError(f"{name} contains NaN or inf")


def gather_ctrl(excitation: torch.Tensor, motor: torch.Tensor, actuator_rows: torch.Tensor,
                zero_row: bool) -> torch.Tensor:
    """MuJoCo ``ctrl`` (B, U) from muscle excitations (B, M) and motor controls (B, K): column u is
    column ``actuator_rows[u]`` of [excitation | motor | 0] (:attr:`ElbowModel.actuator_rows`; the zero
    column only where ``zero_row``, an actuator that is neither).

    A gather from one concatenation rather than a scatter into zeros: the same values, and forward-mode
    tangents survive Inductor (``index_copy`` into a zero tensor loses them there, torch 2.13)."""
    parts = [excitation, motor]
    if zero_row:
        parts.append(excitation.new_zeros(excitation.shape[0], 1))
    return torch.cat(parts, 1).index_select(1, actuator_rows)


def _t(x, dtype, device) -> torch.Tensor:
    return torch.as_tensor(np.asarray(x), dtype=dtype, device=device)


class _ObserveTerms(NamedTuple):
    """The parameter-only terms of :meth:`ElbowPlant.observe` (batch-last columns)."""

    muscle_gear: torch.Tensor  # (M, 1)
    muscle: MuscleConstants  # E2, (M, 1) columns, (M, B) with per-trial scales


class _AdvanceTerms(NamedTuple):
    """The parameter-only terms of :meth:`ElbowPlant.advance` (batch-last columns)."""

    activation: ActivationConstants  # E3, (M, 1)
    ctrl_clamp: str  # "all", "none" or "some" actuators clamped to ctrlrange
    ctrl_limited: torch.Tensor  # (U, 1) bool
    ctrl_low: torch.Tensor  # (U, 1)
    ctrl_high: torch.Tensor
    act_clamp: str  # "all", "none" or "some" muscles clamped to actrange
    act_limited: torch.Tensor  # (M, 1) bool
    act_low: torch.Tensor  # (M, 1)
    act_high: torch.Tensor
    motor_gain: torch.Tensor  # (K, 1)
    motor_gear: torch.Tensor  # (K, 1)
    timestep: torch.Tensor  # 0-d, s (an eager op with a Python scalar costs ~0.7 µs more)
    damping: torch.Tensor  # 0-d, N·m·s/rad
    qacc_denominator: torch.Tensor  # 0-d: inertia + h damping (implicit damping, E4) or inertia


_OBSERVE_SOURCES = ("lengthrange", "range_", "force", "lmin", "lmax", "vmax", "fpmax", "fvmax", "muscle_gear",
                    "force_scale_t", "fpmax_scale_t")
_ADVANCE_SOURCES = ("tau_act", "tau_deact", "tau_smooth", "ctrl_limited", "ctrl_low", "ctrl_high", "act_limited",
                    "act_low", "act_high", "motor_gain", "motor_gear")


def _clamp_kind(limited: torch.Tensor, known: bool) -> str:
    if not known:
        return "some"
    return "all" if bool(limited.all()) else ("some" if bool(limited.any()) else "none")


class ElbowPlant(torch.nn.Module):
    """Batched MuJoCo-equivalent elbow (docs/physics.md §2), a ``torch.nn.Module`` of buffers.

    Args:
        model: a parsed model, an MJCF path, or ``None`` for the project's model.
        gravity: ``True``/``False`` to switch gravity on/off (the stretch experiments use off);
            ``None`` keeps the file's setting.
        dtype, device: of every buffer; ``.to()`` works as for any module.
    """

    def __init__(self, model: ElbowModel | str | None = None, *, gravity: bool | None = None,
                 dtype: torch.dtype = torch.float64, device: torch.device | str | None = None):
        super().__init__()
        check_dtype(dtype)
        if not isinstance(model, ElbowModel):
            model = load_model(model)
        self.model = model
        self.gravity_on = model.gravity_enabled if gravity is None else bool(gravity)
        mus, mot, jnt = model.muscles, model.motors, model.joint
        self.timestep = model.timestep
        self.n_muscles = len(mus.names)
        self.n_actuators = model.n_actuators
        self.muscle_names = mus.names
        self.actuator_names = model.actuator_names
        self.paths = MusclePaths(model, dtype=dtype, device=device)
        T = lambda x: _t(x, dtype, device)  # noqa: E731
        for name, value in dict(
            lengthrange=mus.lengthrange, range_=mus.range, force=mus.force,
            lmin=mus.lmin, lmax=mus.lmax, vmax=mus.vmax, fpmax=mus.fpmax, fvmax=mus.fvmax, muscle_gear=mus.gear,
            tau_act=mus.tau_act, tau_deact=mus.tau_deact, tau_smooth=mus.tau_smooth,
            ctrl_low=model.mj_model.actuator_ctrlrange[:, 0], ctrl_high=model.mj_model.actuator_ctrlrange[:, 1],
            act_low=mus.actrange[:, 0], act_high=mus.actrange[:, 1], motor_gear=mot.gear, motor_gain=mot.gain,
        ).items():
            self.register_buffer(name, T(value))
        ctrl_limited = np.asarray(model.mj_model.actuator_ctrllimited, dtype=bool) & model.clampctrl
        self.register_buffer("ctrl_limited", torch.as_tensor(ctrl_limited, device=device), persistent=False)
        self.register_buffer("act_limited", torch.as_tensor(mus.actlimited, device=device), persistent=False)
        self.any_act_limited = bool(np.any(mus.actlimited))  # a Python bool: no sync in the step
        self.register_buffer("muscle_ctrl_index", torch.as_tensor(mus.actuator_ids, device=device), persistent=False)
        self.register_buffer("motor_ctrl_index", torch.as_tensor(mot.actuator_ids, device=device), persistent=False)
        self.register_buffer("muscle_tendon", torch.as_tensor(mus.tendon_ids, device=device), persistent=False)
        self._tendon_identity = list(np.asarray(mus.tendon_ids).tolist()) == list(range(len(model.tendons)))
        self.register_buffer("actuator_rows", torch.as_tensor(model.actuator_rows, device=device), persistent=False)
        self._actuator_zero_row = model.has_other_actuators
        self.inertia = jnt.inertia
        self.damping = jnt.damping
        self.stiffness = jnt.stiffness
        self.spring_ref = jnt.spring_ref_rad
        self.eulerdamp = model.eulerdamp
        self.q_range = jnt.range_rad
        self.joint_limited = jnt.limited
        # gravity: generalized force of the moving bodies' weights, sum_i m_i g·(a × (c_i - o))
        moving = [b for b in range(len(model.body_names)) if model.moving_body[b] and model.body_mass[b] > 0]
        self.gravity_bodies = moving
        self.register_buffer("gravity_vec", T(model.gravity if self.gravity_on else np.zeros(3)))
        self.register_buffer("gravity_mass", T(model.body_mass[moving]))
        self.register_buffer("gravity_com", T(model.body_com_local[moving]))
        if self.gravity_on and moving:
            from torchelbow.model.kinematics import ElbowKinematics
            self.gravity_kinematics = ElbowKinematics(model, moving + [jnt.body_id], dtype=dtype, device=device)
        else:
            self.gravity_kinematics = None
        self.register_buffer("axis_local", T(jnt.axis_local / np.linalg.norm(jnt.axis_local)))
        self.register_buffer("anchor_local", T(jnt.anchor_local))
        # per-trial muscle scales (None: every trial has the model's muscles); see with_muscle_scales
        self.force_scale_t: torch.Tensor | None = None
        self.fpmax_scale_t: torch.Tensor | None = None
        # the step's parameter-only terms, (sources, versions, terms), see _terms
        self._observe_cache: tuple | None = None
        self._advance_cache: tuple | None = None

    def with_muscle_scales(self, force_scale: torch.Tensor, passive_scale: torch.Tensor | None = None) -> ElbowPlant:
        """A copy of this plant whose trials have their own muscle strength and passive force.

        In trial ``b`` muscle ``m``'s E2 force becomes
        ``-force_scale[b,m]*F0*FL*FV*act - passive_scale[b,m]*F0*fpmax*FP``: ``force_scale`` (B, M) > 0
        scales the active force (strength), ``passive_scale`` (B, M) ≥ 0 (default 1) the passive
        force, independently (stiffer or laxer passive tissue at any strength). The copy shares every other buffer and only runs batches of B trials;
        the model's own buffers (``force``, ``fpmax``, used e.g. by ``derive_normalizers``) are
        unchanged. Differentiable in both scales.

        Raises:
            ValueError/TypeError: wrong shape, dtype or device, non-finite, ``force_scale`` ≤ 0 or
                ``passive_scale`` < 0, naming the argument.
        """
        def check(x, name, low_ok):
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor (batch, n_muscles={self.n_muscles}), "
                                f"got {type(x).__name__}")
            if x.ndim != 2 or x.shape[1] != self.n_muscles or x.shape[0] < 1:
                raise ValueError(f"{name} must have shape (batch, n_muscles={self.n_muscles}) in muscle order "
                                 f"{list(self.muscle_names)}, got {tuple(x.shape)}")
            if x.dtype != self.dtype or x.device != self.device:
                raise TypeError(f"{name} is {x.dtype} on {x.device}; the plant is {self.dtype} on {self.device}")
            v = x.detach()
            if not bool(torch.isfinite(v).all()) or not bool((v > 0).all() if not low_ok else (v >= 0).all()):
                bound = "[0, inf)" if low_ok else "(0, inf)"
                raise ValueError(f"{name} must be finite and lie in {bound}, got min {float(v.min())}")

        check(force_scale, "force_scale", low_ok=False)
        if passive_scale is None:
            passive_scale = torch.ones_like(force_scale)
        check(passive_scale, "passive_scale", low_ok=True)
        if passive_scale.shape != force_scale.shape:
            raise ValueError(f"passive_scale {tuple(passive_scale.shape)} and force_scale {tuple(force_scale.shape)} "
                             "must have the same shape")
        new = copy.copy(self)  # shares buffers and submodules, not the dicts that hold them
        new._buffers, new._modules, new._parameters = dict(self._buffers), dict(self._modules), dict(self._parameters)
        # batch-last (M, B) like the step's per-muscle quantities; E2's passive term is F0*fpmax*FP,
        # so fpmax carries passive_scale / force_scale to undo the strength in it
        new.force_scale_t = force_scale.T.contiguous()
        new.fpmax_scale_t = (passive_scale / force_scale).T.contiguous()
        return new

    def __getstate__(self) -> dict:
        # the step's parameter-only terms are derived (rebuilt on first use): not part of the plant's
        # state, so two equal plants pickle alike (the ahead-of-time builds' key, torchelbow.sim.aot)
        state = dict(self.__dict__)
        state["_observe_cache"] = state["_advance_cache"] = None
        return state

    @property
    def trial_batch(self) -> int | None:
        """B of :meth:`with_muscle_scales` (the only batch this plant runs), ``None`` for any batch."""
        return None if self.force_scale_t is None else int(self.force_scale_t.shape[1])

    def _apply(self, fn, recurse=True):  # .to()/.double() move the per-trial scales with the buffers
        out = super()._apply(fn, recurse)
        if self.force_scale_t is not None:
            self.force_scale_t = fn(self.force_scale_t)
            self.fpmax_scale_t = fn(self.fpmax_scale_t)
        self._observe_cache = self._advance_cache = None
        return out

    # ------------------------------------------------------------------ helpers
    @property
    def dtype(self) -> torch.dtype:
        return self.force.dtype

    @property
    def device(self) -> torch.device:
        return self.force.device

    @property
    def optimal_length(self) -> torch.Tensor:
        """MuJoCo's L0 = (LR1 - LR0) / max(mjMINVAL, range1 - range0) per muscle, m (E2).

        Computed from the ``lengthrange`` and ``range_`` buffers on every use (not stored), so that it
        follows them when they are replaced, e.g. by tensors that require grad.
        """
        return (self.lengthrange[:, 1] - self.lengthrange[:, 0]) / torch.clamp(
            self.range_[:, 1] - self.range_[:, 0], min=MJ_MINVAL)

    def initial_state(self, q: torch.Tensor | float, qdot: torch.Tensor | float = 0.0,
                      act: torch.Tensor | float = 0.0, batch_size: int | None = None) -> PlantState:
        """Build a :class:`PlantState` on this plant's dtype/device, broadcasting scalars.

        ``q``, ``qdot``: scalar or (B,); ``act``: scalar, (M,) or (B, M).

        Raises:
            ValueError/TypeError: as :meth:`check_state`, naming the field.
        """
        def tensor(x, name):
            try:
                return torch.as_tensor(x, dtype=self.dtype, device=self.device)
            except (TypeError, ValueError, RuntimeError) as exc:
                raise TypeError(f"{name} must be a number or a tensor of numbers, got {type(x).__name__}: {exc}") from None

        q, qdot, act = tensor(q, "q"), tensor(qdot, "qdot"), tensor(act, "act")
        B = batch_size or (q.shape[0] if q.ndim else 1)
        q = q.expand(B).clone() if q.ndim == 0 else q
        qdot = qdot.expand(B).clone() if qdot.ndim == 0 else qdot
        if act.ndim <= 1:
            if act.ndim == 1 and act.shape[0] != self.n_muscles:
                raise ValueError(f"act must be a scalar, (n_muscles={self.n_muscles},) or (batch, n_muscles), "
                                 f"got shape {tuple(act.shape)}")
            act = act.expand(B, self.n_muscles).clone()
        state = PlantState(q, qdot, act)
        self.check_state(state)
        return state

    def check_state(self, state: PlantState) -> None:
        """Raise ``ValueError``/``TypeError`` naming the field for wrong shapes, dtypes, devices,
        non-finite values or a joint angle outside the joint range (see :func:`check_state`), a
        batch other than the per-trial muscle scales' (:meth:`with_muscle_scales`), or a plant dtype
        other than float32/float64 (e.g. after ``.to(torch.float16)``)."""
        check_dtype(self.dtype, "the plant's dtype")
        check_state(state, n_muscles=self.n_muscles, dtype=self.dtype, device=self.device,
                    q_range=self.q_range if self.joint_limited else None)
        if self.trial_batch is not None and state.q.shape[0] != self.trial_batch:
            raise ValueError(f"state has batch {state.q.shape[0]}; this plant's muscle scales are for "
                             f"{self.trial_batch} trials (with_muscle_scales)")

    def check_ctrl(self, ctrl: torch.Tensor, batch: int, name: str = "ctrl") -> None:
        """Raise for a control of wrong shape/dtype/device or with NaN/inf (see :func:`check_ctrl`)."""
        check_ctrl(ctrl, batch, n_actuators=self.n_actuators, dtype=self.dtype, device=self.device, name=name,
                   actuator_names=self.actuator_names)

    def make_ctrl(self, excitation: torch.Tensor | None = None, motor: torch.Tensor | None = None,
                  batch_size: int | None = None) -> torch.Tensor:
        """Assemble a MuJoCo ``ctrl`` vector (B, U) from muscle excitations (B, M) and motor
        controls (B,) or (B, K); missing parts are zero."""
        ref = excitation if excitation is not None else motor
        B = batch_size if ref is None else ref.shape[0]
        like = dict(dtype=self.dtype, device=self.device)
        excitation = torch.zeros(B, self.n_muscles, **like) if excitation is None else excitation.to(**like)
        motor = torch.zeros(B, len(self.motor_ctrl_index), **like) if motor is None else motor.to(**like).reshape(B, -1)
        return gather_ctrl(excitation, motor, self.actuator_rows, self._actuator_zero_row)

    # ------------------------------------------------------------------ dynamics
    # The step computes batch-last: per-muscle quantities are (M, B) tensors (batch innermost, so
    # that a compiled step vectorises along the batch), parameters (M, 1) columns. The public
    # Observation/StepResult fields are batch-first (B, M) views of them (``.T``, no copy).
    #
    # The terms that depend on parameters only (E2's piece widths, L0, the columns, ...) are built
    # once and reused while their source buffers stay the same tensors with the same version
    # counter (an eager step costs ~2 µs per op, whatever the op; these were ~40 % of the plant's
    # own ops). They are rebuilt on every call where a source requires grad (each call then has
    # its own graph) and inside torch.compile (computed in the traced step).
    def _terms(self, slot: str, names: tuple[str, ...], build, scalars: tuple = ()):
        sources = tuple(getattr(self, n) for n in names)
        if torch.compiler.is_compiling():
            return build(False)
        if torch.is_grad_enabled() and any(t is not None and t.requires_grad for t in sources):
            return build(False)
        try:
            versions = tuple(-1 if t is None else t._version for t in sources) + scalars
        except RuntimeError:  # inference tensors have no version counter: no reuse
            return build(False)
        hit = getattr(self, slot)
        if hit is not None and hit[1] == versions and all(a is b for a, b in zip(hit[0], sources)):
            return hit[2]
        terms = build(True)
        setattr(self, slot, (sources, versions, terms))
        return terms

    def _observe_terms(self) -> _ObserveTerms:
        def build(known: bool) -> _ObserveTerms:
            c = self._col
            f0, fpmax = c(self.force), c(self.fpmax)
            if self.force_scale_t is not None:  # per-trial strength and passive force, (M, B)
                f0, fpmax = f0 * self.force_scale_t, fpmax * self.fpmax_scale_t
            muscle = muscle_constants(lengthrange=self.lengthrange.unsqueeze(1), range_=self.range_.unsqueeze(1),
                                      optimal_length=c(self.optimal_length), force=f0, lmin=c(self.lmin),
                                      lmax=c(self.lmax), vmax=c(self.vmax), fpmax=fpmax, fvmax=c(self.fvmax))
            return _ObserveTerms(c(self.muscle_gear), muscle)

        return self._terms("_observe_cache", _OBSERVE_SOURCES, build)

    def _advance_terms(self) -> _AdvanceTerms:
        def build(known: bool) -> _AdvanceTerms:
            # ``known``: the where-free forms may be chosen from the values (one host sync per build)
            c = self._col
            smooth_any = bool((self.tau_smooth >= MJ_MINVAL).any()) if known else True
            act_kind = _clamp_kind(self.act_limited, known) if self.any_act_limited else "none"
            h = self.timestep
            den = self.inertia + h * self.damping if self.eulerdamp else self.inertia  # E4
            scalars = [torch.full((), v, dtype=self.dtype, device=self.device) for v in (h, self.damping, den)]
            return _AdvanceTerms(
                activation_constants(c(self.tau_act), c(self.tau_deact), c(self.tau_smooth), smooth_any),
                _clamp_kind(self.ctrl_limited, known), c(self.ctrl_limited), c(self.ctrl_low), c(self.ctrl_high),
                act_kind, c(self.act_limited), c(self.act_low), c(self.act_high), c(self.motor_gain),
                c(self.motor_gear), *scalars)

        return self._terms("_advance_cache", _ADVANCE_SOURCES, build,
                           (self.timestep, self.damping, self.inertia, self.eulerdamp, self.any_act_limited))

    def _col(self, x: torch.Tensor) -> torch.Tensor:
        return x.unsqueeze(-1)

    def observe(self, state: PlantState, time: torch.Tensor | float = 0.0) -> Observation:
        """Position- and velocity-stage quantities at ``state`` (no control needed)."""
        q, qdot, act = state
        k = self._observe_terms()
        tendon_length, tendon_moment = self.paths.forward_t(q)  # E1, (n_tendons, B)
        if not self._tendon_identity:
            tendon_length, tendon_moment = tendon_length[self.muscle_tendon], tendon_moment[self.muscle_tendon]
        length = tendon_length * k.muscle_gear  # (M, B)
        moment = tendon_moment * k.muscle_gear
        velocity = moment * qdot
        force = muscle_force_from(k.muscle, length, velocity, act.T)  # E2
        passive = self._gravity_torque(q)
        if self.stiffness != 0:
            passive = passive - self.stiffness * (q - self.spring_ref)
        # float64 clock in every dtype: float32 k·h rounds a reference's switch time to either side
        time = torch.as_tensor(time, dtype=torch.float64, device=self.device).expand(q.shape[0])
        return Observation(time, q, qdot, act, length.T, velocity.T, moment.T, force.T, (moment * force).T, passive)

    def _gravity_torque(self, q: torch.Tensor) -> torch.Tensor:
        if self.gravity_kinematics is None:
            return torch.zeros_like(q)
        rot, pos = self.gravity_kinematics(q)
        com = torch.einsum("bnij,nj->bni", rot[:, :-1], self.gravity_com) + pos[:, :-1]
        axis = rot[:, -1] @ self.axis_local
        anchor = rot[:, -1] @ self.anchor_local + pos[:, -1]
        lever = torch.linalg.cross(axis.unsqueeze(1).expand_as(com), com - anchor.unsqueeze(1))
        return ((lever @ self.gravity_vec) * self.gravity_mass).sum(-1)

    def advance(self, state: PlantState, ctrl: torch.Tensor, obs: Observation) -> StepResult:
        """Euler step from ``state`` with control ``ctrl`` (B, U), reusing ``obs = observe(state)``."""
        q, qdot, act = state
        k = self._advance_terms()
        h = k.timestep
        ctrl = ctrl.T  # (U, B)
        if k.ctrl_clamp == "all":
            ctrl = torch.minimum(torch.maximum(ctrl, k.ctrl_low), k.ctrl_high)
        elif k.ctrl_clamp == "some":
            ctrl = torch.where(k.ctrl_limited, torch.minimum(torch.maximum(ctrl, k.ctrl_low), k.ctrl_high), ctrl)
        excitation = ctrl[self.muscle_ctrl_index]  # (M, B)
        act = act.T
        act_dot = activation_rate_from(k.activation, excitation, act)  # E3
        motor_force = k.motor_gain * ctrl[self.motor_ctrl_index]  # (K, B)
        motor_torque = (k.motor_gear * motor_force).sum(0)
        joint_torque = obs.muscle_torque.T.sum(0) + motor_torque + obs.passive_torque  # E4 tau_other
        qacc = (joint_torque - k.damping * qdot) / k.qacc_denominator  # E4 (implicit damping if eulerdamp)
        qdot_next = qdot + h * qacc
        q_next = q + h * qdot_next
        act_next = act + h * act_dot
        if k.act_clamp == "all":
            act_next = torch.minimum(torch.maximum(act_next, k.act_low), k.act_high)
        elif k.act_clamp == "some":
            act_next = torch.where(k.act_limited, torch.minimum(torch.maximum(act_next, k.act_low), k.act_high),
                                   act_next)
        # actuator order: rows of [muscle forces; motor forces; 0] picked by actuator_rows (a gather, no scatter)
        parts = [obs.muscle_force.T, motor_force]
        if self._actuator_zero_row:  # an actuator that is neither a muscle nor a motor
            parts.append(torch.zeros_like(motor_torque).unsqueeze(0))
        parts = torch.cat(parts, 0)
        actuator_force = parts[self.actuator_rows]
        return StepResult(PlantState(q_next, qdot_next, act_next.T), obs, ctrl.T, actuator_force.T, motor_torque,
                          joint_torque, qacc)

    def step(self, state: PlantState, ctrl: torch.Tensor, time: torch.Tensor | float = 0.0) -> StepResult:
        """One MuJoCo step (``mj_step`` with the Euler integrator) from ``state`` under ``ctrl`` (B, U)."""
        return self.advance(state, ctrl, self.observe(state, time))
