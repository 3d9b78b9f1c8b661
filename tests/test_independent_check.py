"""The independent simulator (experiments/independent_check.py): its self-checks, and the EKF on one of its trials.

Slow (a few seconds of simulation and a 40 s EKF run); run with ``-m slow``.
"""

import importlib.util
import pathlib
import sys

import numpy as np
import pytest

_PATH = pathlib.Path(__file__).resolve().parents[1] / "experiments" / "independent_check.py"


def _module():
    spec = importlib.util.spec_from_file_location("independent_check", _PATH)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up by name
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.slow
def test_independent_simulator_self_checks():
    assert _module().validate()


@pytest.mark.slow
def test_ekf_on_independent_baseline_like_trial(tmp_path):
    ic = _module()
    from fgtrack.ekf import run_ekf
    from fgtrack.recording import read_recording, write_recording

    sc = ic.dataclasses.replace(ic.SCENARIOS["baseline-like"], duration=40.0)
    rec, truth = ic.simulate(sc, seed=0)
    path = tmp_path / "indep.h5"
    write_recording(path, rec)
    rec = read_recording(path)          # the file contract, not the in-memory object
    est = run_ekf(rec)
    assert np.all(np.isfinite(est.p_tb))
    s = ic.score(rec, est, truth)
    # Generous: our own simulator gives 3-8 mm; this guards against gross failures (hundreds of mm).
    assert s["pos"] < 30.0, s
    assert s["glob"] < 5.0, s
