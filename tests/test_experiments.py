"""The experiment scripts run end to end on a tiny configuration (as a user runs them: a subprocess).

Their numbers are the README's; here only that they run and print their tables.
"""

import subprocess
import sys
from pathlib import Path

import pytest

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"


def _run(script: str, *args: str) -> str:
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / script), *args], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return proc.stdout


def test_robustness_script_prints_its_table():
    out = _run("robustness.py", "--seeds", "0", "--estimators", "ekf", "--faults", "saturation", "--duration", "12")
    row = next(line for line in out.splitlines() if line.startswith("saturation"))
    clean, fault, ratio = (float(v) for v in row.split()[3:6])
    assert 0 < clean < 50 and 0 < fault < 50 and ratio == pytest.approx(fault / clean, abs=0.06)


def test_departures_script_prints_its_table():
    out = _run("departures.py", "--estimators", "ekf", "--cases", "default", "--conditions", "3", "--duration", "12")
    assert any(line.startswith("default") and "mm" in line for line in out.splitlines())
