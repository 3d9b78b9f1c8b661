"""Total gaps bridged by the Hermite between the solved edge states (fgtrack.smoother.gaps)."""

from __future__ import annotations

import numpy as np

from fgtrack.simulation import SimulationOptions, simulate
from fgtrack.simulation.faults import FaultOptions
from fgtrack.smoother.gaps import bridge_total_gaps, hermite_bridge, total_gap_runs


def _gap_recording(gap, duration=4.0):
    return simulate(SimulationOptions(condition=3, seed=3, duration=duration, ideal=True,
                                      faults=FaultOptions(gap=gap)))


def test_total_gap_runs_need_every_unit_lost_and_a_minimum_length():
    rec = _gap_recording((1.0, 1.0))
    (a, b), = total_gap_runs(rec, 0.5)
    assert np.isclose(rec.time[a], 1.0, atol=1 / 60) and np.isclose(rec.time[b], 2.0, atol=1 / 60)
    assert total_gap_runs(rec, 1.5) == []
    # One magnetometer still reading: not a total gap.
    rec.mag[a + 3, 2] = 0.1
    assert [r for r in total_gap_runs(rec, 0.0) if r[0] <= a + 3 < r[1]] == []


def test_hermite_bridge_reproduces_a_cubic_and_its_velocity():
    t = np.linspace(0.0, 2.0, 121)
    c = np.array([[0.1, -0.2, 0.3], [0.05, 0.1, -0.02], [-0.03, 0.02, 0.01], [0.01, -0.005, 0.002]])
    p = c[0] + np.outer(t, c[1]) + np.outer(t**2, c[2]) + np.outer(t**3, c[3])
    v = c[1] + 2 * np.outer(t, c[2]) + 3 * np.outer(t**2, c[3])
    pos, vel = hermite_bridge(t, p, v, 20, 100)
    np.testing.assert_allclose(pos, p[20:100], atol=1e-12)
    np.testing.assert_allclose(vel, v[20:100], atol=1e-12)


def test_bridge_total_gaps_replaces_only_the_gap():
    rec = _gap_recording((1.0, 1.0))
    t = rec.time
    p = np.stack([np.sin(t), np.cos(t), t], axis=1) * 0.1
    v = np.stack([np.cos(t), -np.sin(t), np.ones_like(t)], axis=1) * 0.1
    p_gap, v_gap, bridged = bridge_total_gaps(rec, p, v, 0.5)
    (a, b), = total_gap_runs(rec, 0.5)
    assert bridged[a:b].all() and bridged.sum() == b - a
    np.testing.assert_array_equal(p_gap[~bridged], p[~bridged])
    # A smooth path over 1 s: the cubic bridge is within the Hermite error bound h^4/384 max|p''''|.
    h = t[b] - t[a - 1]
    assert np.max(np.abs(p_gap[bridged] - p[bridged])) <= 0.1 * h**4 / 384
    _, _, none = bridge_total_gaps(rec, p, v, np.inf)
    assert not none.any()


def test_cubic_hermite_reproduces_cubics_and_their_slopes():
    """Any cubic is its own Hermite interpolant: values and d/ds at all fractions, one or many rows."""
    from fgtrack.interpolation import cubic_hermite

    rng = np.random.default_rng(4)
    c = rng.normal(size=(4, 5, 3))  # (power, row, axis)
    f = lambda s: sum(c[i] * s[:, None, None] ** i for i in range(4))  # noqa: E731
    df = lambda s: sum(i * c[i] * s[:, None, None] ** (i - 1) for i in range(1, 4))  # noqa: E731
    s = np.linspace(-0.2, 1.2, 15)
    ends = np.array([0.0, 1.0])
    (p0, p1), (m0, m1) = f(ends), df(ends)
    np.testing.assert_allclose(cubic_hermite(s, p0, m0, p1, m1), f(s), atol=1e-12)
    np.testing.assert_allclose(cubic_hermite(s, p0, m0, p1, m1, derivative=True), df(s), atol=1e-12)
    np.testing.assert_allclose(cubic_hermite(s, p0[2], m0[2], p1[2], m1[2]), f(s)[:, 2], atol=1e-12)
