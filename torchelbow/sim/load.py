"""Loading a model the torch plant can simulate: parse the MJCF, then check its muscle paths."""

from __future__ import annotations

from pathlib import Path

from torchelbow.model.mjcf import ElbowModel, parse_model
from torchelbow.sim.paths import check_paths_against_mujoco

__all__ = ["load_model"]


def load_model(path: str | Path | None = None, *, xml: str | None = None) -> ElbowModel:
    """Compile an elbow MJCF with MuJoCo, parse it once and check that torchelbow reproduces it.

    Args:
        path: MJCF file; ``None`` → the project's own model (``assets/``).
        xml: an MJCF string instead of a file (``path`` must then be ``None``).

    Raises:
        ModelError: the file is missing, does not compile, or is not a compatible 1-DoF elbow
            (one hinge, spatial tendons with site/sphere/cylinder wrapping, muscles and joint motors,
            muscle paths that torchelbow reproduces: checked against MuJoCo over the joint range by
            :func:`torchelbow.sim.paths.check_paths_against_mujoco`).
    """
    model = parse_model(path, xml=xml)
    check_paths_against_mujoco(model)
    return model
