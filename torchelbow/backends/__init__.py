"""Simulators beside the torch core that implement the same rollout contract: the MuJoCo reference
stepper (:class:`~torchelbow.backends.mujoco.MujocoElbow`). Imports the model and simulation layers."""
