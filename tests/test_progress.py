"""Progress reports of long work: counted right, and without effect on the results."""

import numpy as np

from fgtrack.ekf import run_ekf
from fgtrack.simulation import SimulationOptions, simulate


def test_ekf_progress_counts_every_sample_once_and_changes_nothing():
    rec = simulate(SimulationOptions(condition=3, seed=2, duration=40.0))     # 2400 samples: two stretches
    quiet = run_ekf(rec)
    seen = []
    told = run_ekf(rec, progress=seen.append)
    assert sum(seen) == rec.n and len(seen) >= 2 and all(n > 0 for n in seen)
    for name in ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "cov_p_tb"):
        assert np.array_equal(getattr(quiet, name), getattr(told, name)), name
