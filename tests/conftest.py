"""Shared, session-scoped fixtures: the project model, torch plants and MuJoCo references.

Building a plant costs a pytorch-kinematics chain and a MuJoCo compile, so every test module
shares these. Tests must not modify them; tests that replace plant buffers build their own plant.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

import torchelbow
from torchelbow.model.mjcf import ElbowModel

PROJECT_XML = Path(__file__).resolve().parents[1] / "assets" / "myoelbow_1dof6muscles_1dofexo.xml"


def myo_sim_elbow_xml() -> Path | None:
    """The original MyoSuite model in the ``myo_sim`` package, or None if it is not installed."""
    try:
        import myo_sim
    except ImportError:
        return None
    path = Path(myo_sim.__file__).resolve().parent / "models" / "legacy" / "elbow" / "myoelbow_1dof6muscles_1dofexo.xml"
    return path if path.is_file() else None


def pytest_configure(config) -> None:
    """Under pytest-xdist (the README's test command runs ``-n auto``), each worker takes its share
    of the cores: every worker's torch thread pool on all of them would oversubscribe the machine."""
    workers = os.environ.get("PYTEST_XDIST_WORKER_COUNT")
    if workers:
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // int(workers)))


@pytest.fixture(scope="session")
def myo_sim_xml() -> Path:
    """Path of the original myo_sim elbow MJCF; skips the test when myo_sim is not installed."""
    path = myo_sim_elbow_xml()
    if path is None:
        pytest.skip("myo_sim is not installed")
    return path


@pytest.fixture(scope="session")
def project_xml() -> Path:
    return PROJECT_XML


@pytest.fixture(scope="session")
def model() -> ElbowModel:
    return torchelbow.load_model()


@pytest.fixture(scope="session")
def plants(model) -> dict[bool, torchelbow.ElbowPlant]:
    """float64 torch plants keyed by gravity on (True) / off (False)."""
    return {g: torchelbow.ElbowPlant(model, gravity=g, dtype=torch.float64) for g in (False, True)}


@pytest.fixture(scope="session")
def plant(plants) -> torchelbow.ElbowPlant:
    """The float64 plant of the stretch experiments (gravity off)."""
    return plants[False]


@pytest.fixture(scope="session")
def mujocos(model):
    """MuJoCo reference paths keyed by gravity on (True) / off (False)."""
    from torchelbow.backends.mujoco import MujocoElbow

    return {g: MujocoElbow(model, gravity=g) for g in (False, True)}


@pytest.fixture(scope="session")
def wrap_switches(model) -> list[dict]:
    """Joint angles where MuJoCo's wrap status of some tendon changes (bisection to 1e-14 rad)."""
    from validate.parity import wrap_switch_angles

    return wrap_switch_angles(model)


@pytest.fixture
def fresh_processes(tmp_path) -> Callable[[str, int], list[dict]]:
    """``run(code, n=2)``: ``code`` in ``n`` fresh Python processes, one after another, sharing one
    compile cache (``tmp_path / "cache"``); returns the JSON each printed after ``RESULT ``."""
    env = dict(os.environ, TORCHINDUCTOR_CACHE_DIR=str(tmp_path / "cache"), PYTHONWARNINGS="ignore")

    def run(code: str, n: int = 2) -> list[dict]:
        results = []
        for _ in range(n):
            proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env)
            assert proc.returncode == 0, proc.stderr[-3000:]
            results.append(json.loads(next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))[7:]))
        return results

    return run
