"""The package's layering, as an import-linter contract (``[tool.importlinter]`` in pyproject.toml):
a new import cycle between layers or an upward import fails the build."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_layer_contract_holds():
    import importlinter  # noqa: F401  (a test extra: a missing install fails, never skips)

    # this interpreter's import-linter (its console script may belong to another environment)
    cmd = [sys.executable, "-c", "import sys; from importlinter.cli import lint_imports_command; "
           "sys.exit(lint_imports_command())", "--config", str(ROOT / "pyproject.toml")]
    out = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert "1 kept, 0 broken" in out.stdout, out.stdout


def test_package_modules_never_import_validate_or_train():
    offenders = []
    for path in (ROOT / "torchelbow").rglob("*.py"):
        for line in path.read_text().splitlines():
            s = line.strip()
            if s.startswith(("import validate", "from validate", "import train", "from train")):
                offenders.append(f"{path.relative_to(ROOT)}: {s}")
    assert not offenders, offenders


def test_public_api_from_the_top_level():
    import torchelbow

    for name in ("run_stretch", "StretchProtocol", "Trial", "ReflexParams", "ReflexConfig", "RecordedTrajectory",
                 "ElbowPlant", "rollout", "analyze", "fit_reflex", "MujocoElbow", "Simulator", "ReflexLaw",
                 "SmoothRampAndHold", "PassiveCompensation", "protocol_profile", "reflex_torque"):
        assert name in torchelbow.__all__, name
        assert getattr(torchelbow, name).__module__.startswith("torchelbow."), name
    assert all(hasattr(torchelbow, n) for n in torchelbow.__all__)
