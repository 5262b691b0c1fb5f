"""The wheel carries what an installed se23gen needs to generate code and fly."""

from __future__ import annotations

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_wheel_carries_templates_configs_and_the_bridge(tmp_path):
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "-q", "-w", str(tmp_path), str(ROOT)],
        check=True,
        capture_output=True,
        timeout=300,
    )
    (wheel,) = tmp_path.glob("se23gen-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    templates = {p.name for p in (ROOT / "templates").glob("*.j2")}
    assert templates and {f"se23gen/_templates/{t}" for t in templates} <= names
    assert {"se23gen/configs/mpc.toml", "se23gen/configs/mpc-paper.toml"} <= names
    assert {"firmware_bridge/companion.py", "firmware_bridge/sitl/__init__.py"} <= names
    assert {"se23gen/sim/vehicle.py", "firmware_bridge/sitl/autopilot.py"} <= names
    assert any(n.endswith("entry_points.txt") for n in names)
