"""The package stands alone: its wheel, installed outside the checkout, runs a shipped
scenario and the demo from another directory (scenarios, DBC and parameter file are package
data)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """This checkout built as a wheel (no network: this environment's setuptools) and
    installed into a directory of its own."""
    base = tmp_path_factory.mktemp("install")
    wheel_dir, target = base / "wheel", base / "site"
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps",
                    "--no-build-isolation", "-w", str(wheel_dir), str(ROOT)], check=True,
                   capture_output=True, timeout=300, cwd=base)
    wheels = list(wheel_dir.glob("*.whl"))
    assert len(wheels) == 1
    subprocess.run([sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target",
                    str(target), str(wheels[0])], check=True, capture_output=True, timeout=300)
    return target


def run_installed(target: Path, *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(target)}
    return subprocess.run([str(target / "bin" / "clutch-sim"), *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=180)


def test_the_installed_package_is_the_one_that_runs(installed: Path, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(installed)}
    out = subprocess.run([sys.executable, "-c", "import sim_bus, ecu, dbc; print(sim_bus.__file__,"
                          " ecu.__file__, dbc.DBC_PATH)"], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=60, check=True)
    assert all(p.startswith(str(installed)) for p in out.stdout.split())


def test_clutch_sim_runs_a_shipped_scenario_by_name_from_any_directory(
        installed: Path, tmp_path: Path) -> None:
    out = run_installed(installed, "run", "fig3-nominal", "--report", "r.json", cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-2000:]
    assert "PASSED" in out.stdout and (tmp_path / "r.json").exists()
    fault = run_installed(installed, "run", "stall-ecu", cwd=tmp_path)
    assert fault.returncode == 0, fault.stdout[-1500:]
    unknown = run_installed(installed, "run", "no-such-scenario", cwd=tmp_path)
    assert unknown.returncode == 2 and "shipped: area-sequence" in unknown.stderr


def test_clutch_sim_demo_runs_from_any_directory(installed: Path, tmp_path: Path) -> None:
    out = run_installed(installed, "demo", "fig3-nominal", "--out", "out", "--no-realtime",
                        cwd=tmp_path)
    assert out.returncode in (0, 1), out.stdout[-2000:] + out.stderr[-2000:]
    assert "control:" in out.stdout and (tmp_path / "out" / "demo.json").exists()
