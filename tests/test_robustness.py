"""Robustness of both estimators to the simulator's faults (issue #6).

For each fault, on a realistic condition-3 trial, the position RMS after the
first SKIP_S seconds must stay within RMS_FACTOR times that of the same seed
without the fault (everything else the seed draws is unchanged), and the
estimate must be finite everywhere. The hand out of reach for 20 s is judged
as the issue states it: bounded while away (the measurement volume holds the
estimate), recovered within RECOVERY_S of coming back, and the RMS outside the
excursion and its recovery within RMS_FACTOR of the clean trial's. Both
estimators must give bit-identical estimates for the same input twice.

Cost: the EKF takes 1-3 s per 30-s trial, the smoother 15-45 s, so the default
suite runs the EKF on every fault (seed 0) and the smoother on the saturation
fault and on a short determinism trial; everything else is ``slow``.
``experiments/robustness.py`` prints the whole table.
"""

from __future__ import annotations

import numpy as np
import pytest

from fgtrack.evaluation import evaluate, gap_oracle_error_mm
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.faults import FaultOptions

CONDITION = 3
DURATION = 30.0
#: Left out at the start of every trial [s].
SKIP_S = 5.0
#: Allowed growth of the position RMS with a fault.
RMS_FACTOR = 1.5
#: The hand out of reach: leaves at 5 s, 20 s away (plus a 1 s move each way), back on its path at 27 s.
REACH = (5.0, 22.0)
REACH_DURATION = 36.0
RECOVERY_S = 2.0
#: Out of reach, bounded: the estimate stays within the measurement volume (plus this margin) [m] ...
VOLUME_MARGIN = 0.2
#: ... and the error below this [m] (the hand is held about 0.85 m from the panel).
AWAY_BOUND_M = 1.2
#: Recovered: from RECOVERY_S after the return on, the largest error is at most the larger of
#: RECOVERY_FACTOR times the clean trial's over the same samples and that plus RECOVERY_FLOOR_MM.
RECOVERY_FACTOR = 1.5
RECOVERY_FLOOR_MM = 10.0

FAULTS = {
    "packet_loss": FaultOptions(packet_loss=0.10),
    "gap": FaultOptions(gap=(DURATION / 2, 2.0)),
    "saturation": FaultOptions(mag_range=50.0),
    "out_of_reach": FaultOptions(out_of_reach=REACH),
    "disturbance": FaultOptions(disturbance=(1, DURATION / 3, 10.0)),
}


def _duration(fault: str) -> float:
    return REACH_DURATION if fault == "out_of_reach" else DURATION


def _run(estimator: str, rec):
    if estimator == "ekf":
        from fgtrack.ekf import run_ekf

        return run_ekf(rec)
    from fgtrack.smoother import run_smoother

    return run_smoother(rec)


_CACHE: dict = {}


def trial(estimator: str, fault: str | None, seed: int, duration: float):
    """(recording, estimate) of one trial, cached for the session (the clean trial serves every fault)."""
    key = (estimator, fault, seed, duration)
    if key not in _CACHE:
        faults = FAULTS[fault] if fault else FaultOptions()
        rec = simulate(SimulationOptions(condition=CONDITION, seed=seed, duration=duration, faults=faults))
        _CACHE[key] = rec, _run(estimator, rec)
    return _CACHE[key]


def errors_mm(rec, est):
    s = evaluate(rec, est, skip=SKIP_S).series
    assert s.covered.all()
    return s.time, s.pos_err_mm


def rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def assert_finite(est):
    for name in ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field"):
        assert np.all(np.isfinite(getattr(est, name))), name


def check_fault(estimator: str, fault: str, seed: int) -> None:
    duration = _duration(fault)
    rec0, est0 = trial(estimator, None, seed, duration)
    rec1, est1 = trial(estimator, fault, seed, duration)
    assert_finite(est1)
    t, e0 = errors_mm(rec0, est0)
    _, e1 = errors_mm(rec1, est1)
    if fault != "out_of_reach":
        assert rms(e1) <= RMS_FACTOR * rms(e0), f"RMS {rms(e1):.1f} mm with the fault vs {rms(e0):.1f} mm without"
        return
    start, length = REACH
    back = start + length
    away = (t >= start) & (t < back + RECOVERY_S)
    after = t >= back + RECOVERY_S
    # Bounded: inside the measurement volume, no divergence.
    volume = MeasurementVolume.around(rec1.setup.mag_position, 0.8)
    p_away = est1.p_tb[(rec1.time >= start) & (rec1.time < back + RECOVERY_S)]
    excess = np.max(np.abs(p_away - volume.center) - volume.half_size)
    assert excess <= VOLUME_MARGIN, f"estimate {excess:.3f} m outside the measurement volume"
    assert e1[away].max() < 1e3 * AWAY_BOUND_M, f"error {e1[away].max():.0f} mm while away"
    # Recovered within RECOVERY_S of the return.
    bound = max(RECOVERY_FACTOR * e0[after].max(), e0[after].max() + RECOVERY_FLOOR_MM)
    assert e1[after].max() <= bound, (f"max error {e1[after].max():.1f} mm from {back + RECOVERY_S:g} s on "
                                      f"(clean {e0[after].max():.1f} mm)")
    keep = ~away
    assert rms(e1[keep]) <= RMS_FACTOR * rms(e0[keep]), (
        f"RMS outside the excursion {rms(e1[keep]):.1f} mm vs {rms(e0[keep]):.1f} mm without it")


# --------------------------------------------------------------------------- known failures
# Measured with the estimators as of 2026-12-12 12:40 (experiments/robustness.py; "a -> b mm" is the RMS
# without -> with the fault). Non-strict xfail: the suite stays green and an XPASS shows a failure that
# went away (then delete its entry).

_SYSTEMATIC = {
    # Not attainable by a causal estimator: with no data for 2 s the moving hand's path is unknown. Even
    # an oracle that bridges the gap by the minimum-acceleration (Hermite) path through the TRUE states at
    # both of its ends, with clean-trial errors elsewhere, gives whole-trial ratios of up to 5.14 (mean 2.55,
    # seeds 0-4) against the EKF's clean errors (experiments/robustness.py --faults gap). What the EKF does
    # hold is tested in test_gap_is_bridged_and_recovered below.
    ("ekf", "gap"): "EKF: 2.8 -> 13.9 mm over the trial (seeds 0-4); 48.1 mm RMS inside the 2 s without data, "
                    "as good as holding the true pre-gap position (49.7 mm); outside it unchanged (3.0 mm)",
}
_SPORADIC = {
    # The smoother bridges a total gap at the Hermite oracle's level (5.6 / 13.4 / 26.0 mm against 7.1 /
    # 13.8 / 26.0 mm inside the gap), which passes seed 0 (ratio 1.27); on seeds 1 and 2 the oracle
    # itself gives 2.12 and 5.37: the hand's path in those 2 s is far from any smooth bridge.
    ("smoother", "gap", 1): "smoother: 2.1 -> 4.3 mm (ratio 2.10; the oracle bridge's ratio 2.12)",
    ("smoother", "gap", 2): "smoother: 1.4 -> 7.6 mm (ratio 5.42; the oracle bridge's ratio 5.37)",
}


def _case(estimator: str, fault: str, seed: int, slow: bool = False):
    marks = [pytest.mark.slow] if slow else []
    reason = _SYSTEMATIC.get((estimator, fault)) or _SPORADIC.get((estimator, fault, seed))
    if reason:
        marks.append(pytest.mark.xfail(reason=reason, strict=False))
    return pytest.param(estimator, fault, seed, marks=marks, id=f"{estimator}-{fault}-{seed}")


CASES = (
    [_case("ekf", f, 0) for f in FAULTS]
    + [_case("ekf", f, s, slow=True) for f in FAULTS for s in (1, 2, 3, 4)]
    + [_case("smoother", "saturation", 0)]
    + [_case("smoother", f, s, slow=True) for f in FAULTS for s in (0, 1, 2) if (f, s) != ("saturation", 0)]
    + [_case("smoother", "packet_loss", s, slow=True) for s in (3, 4)]
)


@pytest.mark.parametrize("estimator, fault, seed", CASES)
def test_fault_keeps_the_position_error_bounded(estimator, fault, seed):
    check_fault(estimator, fault, seed)


#: Inside a gap without any data, the RMS error at most this times an oracle's
#: (:func:`fgtrack.evaluation.gap_oracle_error_mm`): for the EKF, holding the true position at the gap's
#: start; for the smoother, the Hermite through the true states at both ends.
GAP_ORACLE_FACTOR = 1.5


@pytest.mark.parametrize("estimator, seed", [("ekf", 0), ("smoother", 0),
                                             *[pytest.param("ekf", s, marks=pytest.mark.slow) for s in (1, 2, 3, 4)],
                                             *[pytest.param("smoother", s, marks=pytest.mark.slow) for s in (1, 2)]])
def test_gap_is_bridged_and_recovered(estimator, seed):
    # What a 2 s gap on every unit allows (the whole-trial 1.5x not always; see the xfails): outside
    # the gap and RECOVERY_S after it, the clean trial's accuracy; inside it, a bridge close to an
    # oracle's that knows the truth at the gap's edges (causal for the EKF, both edges for the smoother).
    start, length = FAULTS["gap"].gap
    rec0, est0 = trial(estimator, None, seed, DURATION)
    rec1, est1 = trial(estimator, "gap", seed, DURATION)
    assert_finite(est1)
    t, e0 = errors_mm(rec0, est0)
    _, e1 = errors_mm(rec1, est1)
    inside = (t >= start) & (t < start + length)
    outside = (t < start) | (t >= start + length + RECOVERY_S)
    assert rms(e1[outside]) <= RMS_FACTOR * rms(e0[outside]), (
        f"RMS outside the gap {rms(e1[outside]):.1f} mm vs {rms(e0[outside]):.1f} mm without it")
    oracle = rms(gap_oracle_error_mm(rec1.reference, t, start, length, causal=estimator == "ekf")[inside])
    assert rms(e1[inside]) <= GAP_ORACLE_FACTOR * oracle, (
        f"RMS inside the gap {rms(e1[inside]):.1f} mm vs {oracle:.1f} mm of the oracle")


@pytest.mark.parametrize("seed", [0, pytest.param(2, marks=pytest.mark.slow), pytest.param(4, marks=pytest.mark.slow)])
def test_ekf_detects_the_disturbed_magnetometer(seed):
    # The paper's proposal: detect local disturbances per magnetometer. The EKF's per-magnetometer
    # gate flags (rejects or inflates) the disturbed one, not the others. Measured share of flagged
    # samples once the object is ramped in: 1.0 / 0.65 / 1.0 / 1.0 / 0.87 for seeds 0-4 (seed 1 has
    # the weakest object, 6 uT), at most 0.04 at the other magnetometers.
    index, start, length = FAULTS["disturbance"].disturbance
    rec, est = trial("ekf", "disturbance", seed, DURATION)
    from fgtrack.ekf import MAG_INFLATED, MAG_REJECTED, MAG_UNUSED

    status = est.extra["mag_status"]
    window = (rec.time >= start + 0.5) & (rec.time < start + length - 0.5)
    st = status[window]
    flagged = np.isin(st, (MAG_REJECTED, MAG_INFLATED)).sum(axis=0) / np.maximum((st != MAG_UNUSED).sum(axis=0), 1)
    assert flagged[index] >= 0.5
    assert np.all(np.delete(flagged, index) <= 0.1)


@pytest.mark.parametrize("seed", [0, *[pytest.param(s, marks=pytest.mark.slow) for s in (1, 2, 3, 4)]])
def test_ekf_error_during_a_disturbance_stays_near_the_clean_trials(seed):
    # Issue #13: while one magnetometer of four is disturbed, the EKF's position RMS over the disturbance
    # (its ramps included) within RMS_FACTOR of the same window of the clean trial, and the disturbed
    # magnetometer readmitted once it agrees again (from 1 s after the object is gone).
    from fgtrack.ekf import MAG_ACCEPTED

    index, start, length = FAULTS["disturbance"].disturbance
    rec0, est0 = trial("ekf", None, seed, DURATION)
    rec1, est1 = trial("ekf", "disturbance", seed, DURATION)
    t, e0 = errors_mm(rec0, est0)
    _, e1 = errors_mm(rec1, est1)
    window = (t >= start) & (t < start + length)
    assert rms(e1[window]) <= RMS_FACTOR * rms(e0[window]), (
        f"RMS during the disturbance {rms(e1[window]):.1f} mm vs {rms(e0[window]):.1f} mm without it")
    after = rec1.time >= start + length + 1.0
    assert np.mean(est1.extra["mag_status"][after, index] == MAG_ACCEPTED) >= 0.9
    # Its calibration map did not absorb the object's field (a few uT: a change of several percent of
    # the earth field's): at the end it differs from the clean trial's no more than the others' maps do.
    from fgtrack.types import Extra

    gain = Extra.CALIBRATION + "mag_gain"                   # the maps at the last sample
    moved = np.abs(est1.extra[gain] - est0.extra[gain]).max(axis=(1, 2))
    assert moved[index] <= 2.0 * np.delete(moved, index).max(), moved


# --------------------------------------------------------------------------- determinism


def _assert_identical(a, b):
    for name in ("time", "p_tb", "v_tb", "q_bt", "q_gb", "earth_field"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert (a.cov_p_tb is None) == (b.cov_p_tb is None)
    if a.cov_p_tb is not None:
        assert np.array_equal(a.cov_p_tb, b.cov_p_tb)
    assert set(a.extra) == set(b.extra)
    for name, value in a.extra.items():
        assert np.array_equal(np.asarray(value), np.asarray(b.extra[name]), equal_nan=True), name


MANY = FaultOptions(packet_loss=0.05, gap=(4.0, 1.0), mag_range=60.0, disturbance=(2, 7.0, 3.0))


@pytest.mark.parametrize("estimator", ["ekf", "smoother"])
def test_same_input_gives_bit_identical_estimates(estimator):
    duration = 12.0 if estimator == "smoother" else DURATION
    opts = SimulationOptions(condition=CONDITION, seed=5, duration=duration, faults=MANY)
    a, b = _run(estimator, simulate(opts)), _run(estimator, simulate(opts))
    assert_finite(a)
    _assert_identical(a, b)
