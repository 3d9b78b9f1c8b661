"""Fixed-lag mode: a sliding window solved like the batch problem, what falls out of it carried as a prior.

Window i covers the samples from ``i * step - margin`` to ``i * step + lag``
(clipped to the recording) and is the batch problem of those samples
(:func:`fgtrack.smoother.batch.solve_stretch`: the same factors, bulk
linearisation and Levenberg-Marquardt); it gives the final estimate of the
samples ``i * step`` to ``(i + 1) * step``. The last window ends at the last
sample and gives every sample not yet given, down to the last one.

Everything before a window's first sample enters it as one Gaussian factor on
that sample's states, the bias block and earth-field knot in use there and the
calibration variables: the previous window's factors on the samples it drops,
linearised at its solution (LM's last linearisation, one converged step from
it), with those samples eliminated (the marginal on what they share with the
rest), held as a ``gtsam.LinearContainerFactor`` (the quadratic in the local
coordinates around that point). Factors on calibration variables alone (the
setup's priors) go into it too: no later window rebuilds them. So the
calibration keeps what every earlier window learnt, as the batch smoother's
does, and the gauge (first position, heading through the field's B_y = 0) is
fixed once, in the first window, which is solved like a batch problem (staged,
local disturbances detected); later windows start from the previous solution
(new samples predicted from it by their IMU factors) in one stage. Each window
rebuilds its own factors from its samples, so factors whose weight depends on
a run of samples (stillness, relative rest) or on statistics of the data
(bridging errors) see the window's part of the run or data only; an IMU
factor whose inputs are those of one an earlier window built (the overlap) is
taken from it (:class:`fgtrack.smoother.problem.ImuCache`: the same inputs
give the same preintegration), and a later window's states are not built
from the initial guess at all.

Each window's Levenberg-Marquardt stops, like the batch's, when an accepted
step lowers its cost by less than ``relative_tolerance`` of it; that cost
includes the carried factor's, which holds the cost of every sample dropped
before, so the test is the batch test on the data seen so far (tighter in
the first windows, while the calibration is still moving). A later window
starts next to its solution (half of it solved already) and converges fast:
typically a large step, one of about 1e-4 relative decrease, then one of a
few 1e-6 that meets the test. So later windows also stop when the next step's
decrease, extrapolated at the rate of the last two (``d_k^2 / d_{k-1}``), is
below 0.3 times the tolerance (:data:`LATER_LM`): that last step is saved,
while a slow, linear tail (steps shrinking by 2-5x each, as while the
calibration moves) still iterates to the plain test. Their Marquardt scaling
``diag(J^T J)`` is their first linearisation's (the damping is 1e-6 to 1e-7 of
it by then; recomputing it costs about 6 % of an iteration).

Measured (``experiments/fixed_lag.py``, conditions 1-3, seeds 0-2, lag 2 s,
with and without this rule side by side, three runs): 1884 instead of 2476 LM
iterations over the 9 trials; CPU time 0.48-0.51x the batch smoother's in
total (0.25-0.71x per trial) instead of 0.65-0.66x (0.46-0.82x); position RMS
per 10-s stretch 0.86-1.06x that of the plain rule (above 1.04x only in
condition 2, seed 1, 20-40 s: the hand still relative to the trunk, where any
change of the iterations moves the estimate by several percent either way).
A factor of 0.5 instead of 0.3 saves 4 % more iterations and costs condition
2, seed 1 another 2-5 %.

Causality: the estimate of sample k is final when it is given, and depends only
on data up to ``k + lag``: on the window that gives it (which ends at or before
``k + lag``) and on the windows before it, which end earlier. Each sample is
given with between ``lag - step`` and ``lag`` seconds of data after it (the
last window's with what there is). The magnetometer noise measured from the
data (:func:`fgtrack.models.noise.measured_mag_noise`) is measured on the first
window's data for the same reason.
"""

from __future__ import annotations

import dataclasses
import time

import gtsam
import numpy as np

from factors import keys
from factors.calibration import read_params
from fgtrack.smoother.batch import StretchResult, read_states, solve_stretch
from fgtrack.smoother.initial import InitialGuess
from fgtrack.smoother.lm import linearize
from fgtrack.smoother.options import SmootherOptions
from fgtrack.smoother.problem import ImuCache, Problem, build_problem

_STATES = "xvhu"  # per keyframe
_FIELDS = ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "bias_base", "bias_target")


#: Levenberg-Marquardt options of the windows after the first (module docstring): stop also when the next
#: step's decrease, extrapolated at the rate of the last two, is below 0.3 times the tolerance (1.0 cut more
#: iterations but left some windows on a slow tail, up to 1.5x the error on their output); Marquardt's
#: scaling from the window's first linearisation.
LATER_LM = dict(rate_tolerance=0.3, fixed_scaling=True)


def schedule(n: int, dt: float, lag: float, step: float, margin: float, spacing: int = 1) -> list[tuple]:
    """The windows of the fixed-lag mode: (k0, k1, out0, out1) sample ranges.

    Window ``k0:k1`` gives the estimates of ``out0:out1``. Starts and steps are
    whole keyframes (``spacing`` samples) so that every window's keyframes are
    samples of the same kind.

    Parameters
    ----------
    n : int
        Samples of the recording.
    dt : float, s
        Sample interval.
    lag, step, margin : float, s
        ``0 < step <= lag``, ``margin >= 0``.
    spacing : int
        Samples per keyframe.
    """
    whole = lambda s: max(spacing, int(round(s / dt / spacing)) * spacing)
    L, S = max(1, int(round(lag / dt))), whole(step)
    M = 0 if margin <= 0 else whole(margin)
    M = max(M, S - L + spacing)  # each window overlaps the one before (by its first sample at least)
    out, i = [], 0
    while True:
        out0, end = i * S, i * S + L
        if end >= n - 1 or out0 + S >= n:
            out.append((max(0, out0 - M), n, out0, n))
            return out
        out.append((max(0, out0 - M), end, out0, out0 + S))
        i += 1


def _first(blocks: np.ndarray) -> np.ndarray:
    """First sample of each block (blocks numbered 0, 1, ... in sample order)."""
    return np.flatnonzero(np.r_[True, np.diff(blocks) != 0])


def marginal(p: Problem, values: gtsam.Values, d: int,
             linearized: gtsam.GaussianFactorGraph | None = None) -> gtsam.LinearContainerFactor | None:
    """The factors of a solved window that involve its samples before ``d``, with those samples eliminated.

    Linearised at ``values`` (the window's solution; ``linearized``: the
    problem's linearisation there if at hand, e.g. LM's last one, with the
    values it was taken at). Returns one factor on what
    the dropped variables share with the rest (the states of keyframe ``d``, the
    bias block and knot of sample ``d``, the calibration), keyed as in that
    window; None when nothing is dropped.
    """
    if d <= 0:
        return None
    dropped = set()
    for c in _STATES:
        dropped.update(gtsam.Symbol(c, int(k)).key() for k in p.keyframes.index[p.keyframes.index < d])
    for blocks, letters in ((p.bias_block, "bc"), (p.knot, "e")):
        for c in letters:
            dropped.update(gtsam.Symbol(c, j).key() for j in range(int(blocks[d])))
    gfg = linearize(p.rest, values, p.batches) if linearized is None else linearized
    part = gtsam.GaussianFactorGraph()
    for i in range(gfg.size()):
        f = gfg.at(i)
        if f is None:
            continue
        ks = f.keys()
        # The factors on calibration variables alone are priors the next window does not rebuild.
        if any(k in dropped for k in ks) or all(chr(gtsam.Symbol(k).chr()) not in _STATES + "bce" for k in ks):
            part.push_back(f)
    order = gtsam.Ordering()
    for j in range(p.ordering.size()):
        if p.ordering.at(j) in dropped:
            order.push_back(p.ordering.at(j))
    try:
        _, rest = part.eliminatePartialMultifrontal(order)
    except RuntimeError:  # indeterminate with Cholesky (long IMU chains at small damping): QR
        _, rest = part.eliminatePartialMultifrontal(order, gtsam.EliminateQR)
    if rest.size() == 0:
        return None
    factor = gtsam.HessianFactor(rest)
    point = gtsam.Values()
    for k in factor.keys():
        _insert(point, k, _value(values, k))
    return gtsam.LinearContainerFactor(factor, point)


def _new_key(key: int, d: int, old: Problem, new: Problem) -> int:
    """The key in the next window (starting ``d`` samples later) of a separator variable of the previous one."""
    s = gtsam.Symbol(key)
    c, j = chr(s.chr()), int(s.index())
    if c in _STATES:
        if j < d or not new.keyframes.is_keyframe[j - d]:
            raise RuntimeError(f"fixed-lag: separator {keys.describe(key)} is not a keyframe of the next window")
        return gtsam.Symbol(c, j - d).key()
    if c in "bce":
        blocks_old = old.knot if c == "e" else old.bias_block
        blocks_new = new.knot if c == "e" else new.bias_block
        k = max(int(_first(blocks_old)[j]), d)  # the block's first sample in the next window
        return gtsam.Symbol(c, int(blocks_new[k - d])).key()
    return key  # calibration


def _start_values(prev: gtsam.Values, p_old: Problem, new: Problem, d: int) -> gtsam.Values:
    """Initial values of the next window (starting ``d`` samples later).

    The previous solution where it has the variables; after its end, bias
    blocks and knots continue its last ones and each unit's states are
    predicted by its IMU factors (the initial guess has no trunk motion).
    """
    n_old = p_old.knot.size
    out = gtsam.Values()
    for c in "bce":
        blocks_new = new.knot if c == "e" else new.bias_block
        blocks_old = p_old.knot if c == "e" else p_old.bias_block
        for j, k in enumerate(_first(blocks_new)):
            if k + d < n_old:
                value = _value(prev, gtsam.Symbol(c, int(blocks_old[k + d])).key())
            else:
                value = _value(out, gtsam.Symbol(c, j - 1).key())
            _insert(out, gtsam.Symbol(c, j).key(), value)
    imu = {}
    for i in range(new.rest.size()):
        f = new.rest.at(i)
        if isinstance(f, (gtsam.ImuFactor, gtsam.CombinedImuFactor)):
            imu[f.keys()[0]] = f
    last = None
    for k in new.keyframes.index:
        k = int(k)
        if k + d < n_old and p_old.keyframes.is_keyframe[k + d]:
            for c in _STATES:
                _insert(out, gtsam.Symbol(c, k).key(), _value(prev, gtsam.Symbol(c, k + d).key()))
        else:
            for pose, vel in ((keys.trunk_pose, keys.trunk_vel), (keys.hand_pose, keys.hand_vel)):
                f = imu[pose(last)]
                state = gtsam.NavState(out.atPose3(pose(last)), out.atVector(vel(last)))
                nxt = f.preintegratedMeasurements().predict(state, out.atConstantBias(f.keys()[4]))
                out.insert(pose(k), nxt.pose())
                out.insert(vel(k), nxt.velocity())
        last = k
    for key in new.values.keys():
        if chr(gtsam.Symbol(key).chr()) not in _STATES + "bce":
            _insert(out, key, _value(prev, key))
    return out


def _value(values: gtsam.Values, key: int):
    c = chr(gtsam.Symbol(key).chr())
    if c in "xh":
        return values.atPose3(key)
    if c in "bc":
        return values.atConstantBias(key)
    return values.atVector(key)


def _insert(values: gtsam.Values, key: int, value) -> None:
    if isinstance(value, (gtsam.Pose3, gtsam.imuBias.ConstantBias)):
        values.insert(key, value)
    else:
        values.insert(key, np.asarray(value, dtype=float))


def windows(rec, options: SmootherOptions) -> list[tuple]:
    """The fixed-lag windows of ``rec`` under ``options`` (:func:`schedule`): (k0, k1, out0, out1)."""
    step = options.lag / 2 if options.lag_step is None else options.lag_step
    return schedule(rec.n, rec.dt, options.lag, min(step, options.lag), options.lag_margin,
                    max(1, int(options.keyframe_spacing)))


def first_window(rec, options: SmootherOptions) -> tuple:
    """(k0, k1, out0, out1) of the first fixed-lag window (:func:`schedule`)."""
    return windows(rec, options)[0]


def smooth_fixed_lag(rec, guess: InitialGuess, options: SmootherOptions) -> StretchResult:
    """Fixed-lag smoothing of ``rec`` with ``options.lag`` seconds of lag (module docstring).

    Parameters
    ----------
    rec : fgtrack.types.Recording
        With the selected magnetometers only.
    guess : InitialGuess
    options : SmootherOptions
        ``lag`` set; ``lag_step``, ``lag_margin``.

    Returns
    -------
    StretchResult
        Each sample's estimate as given by its window; calibration (params) of the last window.
    """
    from fgtrack.smoother.run import slice_recording

    n = rec.n
    plan = windows(rec, options)
    out = {name: None for name in _FIELDS}
    prev = prev_values = None
    later = dataclasses.replace(options, staged=False)  # one stage, from the previous window's solution
    info = dict(iterations=0, initial_cost=0.0, final_cost=0.0, converged=True, qr_steps=0, windows=len(plan),
                build_seconds=0.0, lm_seconds=0.0)
    disturbed = np.zeros((n, rec.setup.n_mag), dtype=bool)
    imu_cache = ImuCache()  # the windows overlap: each interval preintegrated once
    for k0, k1, out0, out1 in plan:
        part, g = slice_recording(rec, k0, k1), guess.slice(k0, k1)
        if prev is None:
            t0 = time.perf_counter()
            problem = build_problem(part, g, options, imu_cache=imu_cache)
            t_build = time.perf_counter() - t0
            solved = solve_stretch(part, g, options, problem)
            solved.build_seconds += t_build
        else:
            t0 = time.perf_counter()
            d = k0 - prev_k0
            # The states start from the previous solution (_start_values), not from the guess (which the
            # first samples' priors need while a window with a margin still starts at the first sample).
            problem = build_problem(part, g, later, start_priors=k0 == 0, guess_states=k0 == 0, imu_cache=imu_cache)
            # At LM's last linearisation, one converged step from the solution: no extra linearisation.
            at, linearized = prev.lm.linearization
            carried = marginal(prev.problem, at, d, linearized)
            if carried is not None:
                problem.rest.add(carried.rekey([_new_key(k, d, prev.problem, problem) for k in carried.keys()]))
            problem.values = start = _start_values(prev_values, prev.problem, problem, d)
            t_build = time.perf_counter() - t0
            solved = solve_stretch(part, g, later, problem, start, LATER_LM)
            solved.build_seconds += t_build
        lm = solved.lm
        states = read_states(lm.values, solved.problem, part, out1 - k0, out0 - k0)
        for name in _FIELDS:
            if out[name] is None:
                out[name] = np.empty((n,) + states[name].shape[1:])
            out[name][out0:out1] = states[name]
        disturbed[k0:k1] |= solved.disturbed
        info["iterations"] += lm.iterations
        info["qr_steps"] += lm.qr_steps
        if prev is None:
            info["initial_cost"] = lm.initial_cost
        info["final_cost"] = lm.final_cost  # the last window's, carried prior (all before it) included
        info["converged"] &= bool(lm.converged)
        info["build_seconds"] += solved.build_seconds
        info["lm_seconds"] += solved.lm_seconds
        prev, prev_values, prev_k0 = solved, lm.values, k0
    info.update(solver="cholesky", n_factors=prev.problem.n_factors, n_variables=prev.problem.values.size(),
                mag_disturbed=int(disturbed.sum()),
                **{f"factors_{k}": v for k, v in prev.problem.counts.items()})
    return StretchResult(params=read_params(prev_values, rec.setup, prev.problem.layout), info=info,
                         mag_disturbed=disturbed, **out)
