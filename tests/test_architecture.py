"""The package's layering, as an import-linter contract (``[tool.importlinter]`` in pyproject.toml):
a new import cycle between layers or an upward import fails the build."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_layer_contract_holds():
    exe = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(exe).exists():
        pytest.fail("lint-imports (import-linter, a test extra) is not installed")
    out = subprocess.run([exe, "--config", str(ROOT / "pyproject.toml")], cwd=ROOT, capture_output=True, text=True)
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
