"""Simulation core: plant state, muscle-path geometry and wrapping, MuJoCo's muscle model, the
Euler step (:class:`~torchelbow.sim.plant.ElbowPlant`) and batched rollouts. Imports only the model layer."""
