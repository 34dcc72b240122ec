"""Conventions every layer shares, each defined once (docs/physics.md §1).

* Angles: the joint coordinate ``q`` (rad, 0 = full extension) and the clinical elbow angle
  ``θ = 180° − degrees(q)`` (180° = extended).
* Time: a run of ``duration_s`` on a grid of step ``h`` has ``n_steps(duration_s, h)`` samples,
  sample ``k`` at ``k · h`` (the same clock on the torch plant and the MuJoCo backend).
* ``MJ_MINVAL``: MuJoCo's ``mjMINVAL``, used where MuJoCo uses it.
* Devices and dtypes: ``resolve_device`` / ``check_dtype`` — the one check of ``device=`` and
  ``dtype=`` arguments (the library and the CLI both call them).
"""

from __future__ import annotations

import math

import torch

__all__ = ["MJ_MINVAL", "clinical_deg_to_joint_rad", "joint_rad_to_clinical_deg", "clinical_velocity_deg_s",
           "n_steps", "step_time_s", "resolve_device", "check_dtype", "SUPPORTED_DTYPES"]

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


#: Floating dtypes the simulator computes in (MuJoCo's float64, and float32 for speed).
SUPPORTED_DTYPES: tuple[torch.dtype, ...] = (torch.float32, torch.float64)


def check_dtype(dtype, name: str = "dtype") -> torch.dtype:
    """``dtype`` as a supported torch dtype (float32 or float64); ``TypeError`` naming ``name`` else
    (float16/bfloat16 lose the muscle model's precision, integer and complex dtypes are not numbers it uses)."""
    if isinstance(dtype, str):
        dtype = {"float32": torch.float32, "float64": torch.float64, "float": torch.float32,
                 "double": torch.float64}.get(dtype.removeprefix("torch."), dtype)
    if dtype not in SUPPORTED_DTYPES:
        raise TypeError(f"{name}={dtype!r} is not supported; choose torch.float32 or torch.float64")
    return dtype


def resolve_device(device, name: str = "device") -> torch.device:
    """``device`` (``None``, a string or a ``torch.device``) as a usable ``torch.device``: ``cpu`` or
    an available ``cuda[:index]``. ``ValueError`` naming ``name``, the allowed values and why otherwise
    (an unknown name, CUDA on a torch built without it or with no GPU visible, an index beyond the
    visible GPUs, or a device type the simulator does not run on: mps, xpu, meta, …)."""
    if device is None:
        return torch.device("cpu")
    try:
        dev = device if isinstance(device, torch.device) else torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ValueError(f"{name}={device!r} is not a device; choose 'cpu' or 'cuda' / 'cuda:<index>'") from None
    if dev.type == "cpu":
        return dev
    if dev.type != "cuda":
        raise ValueError(f"{name}={str(dev)!r}: torchelbow runs on 'cpu' or 'cuda' only (not {dev.type!r})")
    if torch.version.cuda is None:
        raise ValueError(f"{name}={str(dev)!r}: this torch ({torch.__version__}) is built without CUDA; "
                         "use 'cpu' or install a CUDA build of torch")
    count = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if count == 0:
        raise ValueError(f"{name}={str(dev)!r}: no CUDA device is visible (torch.cuda.is_available() is False); "
                         "use 'cpu'")
    index = 0 if dev.index is None else dev.index
    if index >= count:
        raise ValueError(f"{name}={str(dev)!r}: only {count} CUDA device(s) are visible (cuda:0…cuda:{count - 1})")
    return torch.device("cuda", index)
