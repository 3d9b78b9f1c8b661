"""Fixed-lag mode: the window schedule, causality (final after the lag), the carried marginal, the last samples."""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np
import pytest

from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.smoother import SmootherOptions, run_smoother
from fgtrack.smoother.batch import read_states, solve_stretch
from fgtrack.smoother.fixed_lag import _new_key, _start_values, marginal, schedule
from fgtrack.smoother.problem import ImuCache, build_problem
from fgtrack.smoother.run import _initial_guess, slice_recording
from fgtrack.types import Recording
from test_smoother import IDEAL, errors, ideal_ekf, ideal_rec  # noqa: F401 (fixtures)


@pytest.fixture(scope="module")
def rec(ideal_rec):
    return ideal_rec


@pytest.fixture(scope="module")
def ekf(ideal_ekf):
    return ideal_ekf


@pytest.mark.parametrize("lag, step, margin, spacing", [(2.0, 1.0, 0.0, 2), (2.0, 2.0, 0.0, 1), (1.0, 0.5, 1.0, 3),
                                                        (0.5, 0.5, 0.25, 2)])
def test_schedule_gives_every_sample_once_within_the_lag(lag, step, margin, spacing):
    n, dt = 601, 1 / 60
    plan = schedule(n, dt, lag, step, margin, spacing)
    given = np.concatenate([np.arange(o0, o1) for _, _, o0, o1 in plan])
    np.testing.assert_array_equal(given, np.arange(n))
    L = round(lag / dt)
    for i, (k0, k1, o0, o1) in enumerate(plan):
        assert k0 <= o0 < o1 <= k1 and k0 % spacing == 0
        if i < len(plan) - 1:
            assert k1 <= o0 + L  # the first sample given has at most the lag of data after it
            assert plan[i + 1][0] < k1  # the next window starts inside this one (its separator)
    assert plan[-1][1] == n


def _altered(rec: Recording, k: int) -> Recording:
    """``rec`` with every sensor's data after sample ``k`` changed (a different motion would do the same)."""
    rng = np.random.default_rng(1)
    out = dataclasses.replace(rec, mag=rec.mag.copy(), base_acc=rec.base_acc.copy(),
                              target_acc=rec.target_acc.copy(), target_gyr=rec.target_gyr.copy())
    out.mag[k + 1:] *= 1.0 + 0.05 * rng.standard_normal(out.mag[k + 1:].shape)
    out.target_acc[k + 1:] += 0.5
    out.target_gyr[k + 1:] += 0.1
    out.base_acc[k + 1:] -= 0.3
    return out


def test_estimate_is_final_once_the_lag_has_passed(rec, ekf):
    """The output for sample k does not change when the data (and the initial guess) after k + lag are altered."""
    lag = 1.0
    opts = SmootherOptions(lag=lag, **IDEAL)
    k_alter = int(np.searchsorted(rec.time, 5.0))
    other_ekf = dataclasses.replace(ekf, p_tb=ekf.p_tb.copy())
    other_ekf.p_tb[k_alter + 1:] += 0.01
    a = run_smoother(rec, opts, initial=ekf)
    b = run_smoother(_altered(rec, k_alter), opts, initial=other_ekf)
    final = rec.time <= rec.time[k_alter] - lag + 1e-9
    for name in ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field"):
        np.testing.assert_array_equal(getattr(a, name)[final], getattr(b, name)[final], err_msg=name)
    # Not vacuous: what had the altered data in its window did change.
    assert np.abs(a.p_tb[~final] - b.p_tb[~final]).max() > 1e-4


def test_window_started_from_the_carried_marginal_keeps_the_solution():
    """Eliminating a solved window's first second into a prior and solving the rest reproduces that solution."""
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=3.0, n_mag=4))
    opts = SmootherOptions(lag=2.0)
    guess = _initial_guess(rec, None)
    whole = solve_stretch(rec, guess, opts)
    d = 60
    later = dataclasses.replace(opts, staged=False)
    part = slice_recording(rec, d, rec.n)
    problem = build_problem(part, guess.slice(d, rec.n), later, start_priors=False)
    m = marginal(whole.problem, whole.lm.values, d)
    problem.rest.add(m.rekey([_new_key(k, d, whole.problem, problem) for k in m.keys()]))
    rest = solve_stretch(part, guess.slice(d, rec.n), later, problem,
                         _start_values(whole.lm.values, whole.problem, problem, d))
    p_whole = read_states(whole.lm.values, whole.problem, rec, rec.n)["p_tb"][d:]
    p_rest = read_states(rest.lm.values, rest.problem, part, part.n)["p_tb"]
    assert np.abs(p_whole - p_rest).max() < 0.2e-3
    # Without the marginal the same window, solved from the same start, moves away.
    bare = build_problem(part, guess.slice(d, rec.n), later, start_priors=True)
    alone = solve_stretch(part, guess.slice(d, rec.n), later, bare,
                          _start_values(whole.lm.values, whole.problem, bare, d))
    p_alone = read_states(alone.lm.values, alone.problem, part, part.n)["p_tb"]
    assert np.abs(p_whole - p_alone).max() > 5 * np.abs(p_whole - p_rest).max()


@pytest.mark.parametrize("margin", [0.0, 0.5])
def test_last_samples_are_as_good_as_the_others(rec, ekf, margin):
    est = run_smoother(rec, SmootherOptions(lag=1.0, lag_margin=margin, **IDEAL), initial=ekf)
    assert est.attrs["mode"] == "fixed-lag" and est.attrs["lag_windows"] > 10
    _, _, _, rms = errors(est, rec, 1.0)
    end = rec.time >= rec.time[-1] - 1.0
    d_end = np.linalg.norm(est.p_tb[end] - rec.reference.p_tb[end], axis=1)
    assert rms < 2e-3 and d_end.max() < 2e-3


@pytest.mark.parametrize("spacing", [1, 2, 3])
def test_preintegrations_shared_by_overlapping_windows_are_those_built_afresh(spacing):
    """A window built with the cache an overlapping window filled has the IMU factors and deltas of one built alone."""
    rec = simulate(SimulationOptions(condition=3, seed=0, duration=4.0, n_mag=4))
    guess = _initial_guess(rec, None)
    opts = SmootherOptions(keyframe_spacing=spacing)
    cache = ImuCache()
    window = lambda k0, k1, c: build_problem(slice_recording(rec, k0, k1), guess.slice(k0, k1), opts,  # noqa: E731
                                             imu_cache=c)
    window(0, 120, cache)
    filled = len(cache._entries)
    shared, alone = window(60, 180, cache), window(60, 180, None)
    built = sum(isinstance(shared.rest.at(i), gtsam.ImuFactor) for i in range(shared.rest.size()))
    assert 0 < len(cache._entries) - filled < built  # some were shared, the edge and the new ones built
    imu = lambda p: [p.rest.at(i) for i in range(p.rest.size()) if isinstance(p.rest.at(i), gtsam.ImuFactor)]  # noqa
    for a, b in zip(imu(shared), imu(alone), strict=True):
        assert a.keys() == b.keys()
        assert a.error(alone.values) == b.error(alone.values)
    for unit in ("trunk", "hand"):
        for name in ("dt", "dR", "dp", "dv"):
            np.testing.assert_array_equal(getattr(getattr(shared.keyframes, unit), name),
                                          getattr(getattr(alone.keyframes, unit), name))
