"""Model parsing: the MJCF compiled by MuJoCo and laid out as typed arrays (:class:`ElbowModel`),
and the kinematic chain (pytorch-kinematics). The bottom layer: imports only :mod:`torchelbow.conventions`."""

from torchelbow.model.mjcf import ElbowModel, ModelError, parse_model

__all__ = ["ElbowModel", "ModelError", "parse_model"]
