"""Cross-checks and benchmarks of torchelbow against MuJoCo (``python -m validate ...`` from a checkout,
``python -m torchelbow.validate ...`` when installed). The MuJoCo stepper itself is the package's
backend :mod:`torchelbow.backends.mujoco`."""
