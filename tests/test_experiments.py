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


def test_causal_yardstick_scores_the_ekf_against_the_causal_batch():
    out = _run("causal_yardstick.py", "--conditions", "3", "--duration", "14", "--every", "2")
    row = next(line for line in out.splitlines() if line.startswith("| c3 s0"))
    n, ekf, causal, ratio, ekf_all, smoother_all = (float(v) for v in row.strip("|").split("|")[1:])
    assert n == 3 and ratio == pytest.approx(ekf / causal, abs=0.06)
    # Clean condition 3: the EKF near what causality allows, the smoother of the whole trial better still.
    assert 0 < causal < 10 and 0.5 < ratio < 2.0 and smoother_all < ekf_all


def test_causal_yardstick_refuses_a_recording_without_reference(tmp_path):
    import dataclasses

    from fgtrack.recording import write_recording
    from fgtrack.simulation import SimulationOptions, simulate

    rec = dataclasses.replace(simulate(SimulationOptions(condition=3, seed=0, duration=2.0)), reference=None)
    path = tmp_path / "no_reference.h5"
    write_recording(str(path), rec)
    proc = subprocess.run([sys.executable, str(EXPERIMENTS / "causal_yardstick.py"), str(path)],
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 2 and "/reference/p_tb" in proc.stderr
