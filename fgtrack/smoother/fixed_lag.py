"""Fixed-lag mode: gtsam.IncrementalFixedLagSmoother (ISAM2, QR) fed one keyframe (by default: sample) at a time.

The factors are exactly the batch problem's (:func:`fgtrack.smoother.problem.build_problem`):
each factor enters at the step of the newest sample it involves (calibration
variables count as sample 0, an earth-field knot as its first sample), so the
fixed-lag and batch estimates solve the same problem, one causally (up to the
lag) and one offline. A sample's estimate is taken when it is about to leave
the window (about ``lag`` seconds after it), i.e. with ``lag`` seconds of
future data; the last ``lag`` seconds come from the final window.

Unlike the batch problem, the first trunk and hand poses get weak priors at
the initial guess (0.2 rad, 0.1 m): early steps would otherwise be rank
deficient. New variables start from the previous keyframe's estimate moved by
the initial guess's change since then. With ``keyframe_spacing`` > 1 there is
one update per keyframe, and a sample between keyframes (whose factors involve
only its keyframe's variables) enters with its keyframe. Calibration variables
get their timestamp renewed every step so that they are never marginalised.
QR factorisation: with Cholesky ISAM2 threw IndeterminateLinearSystem on these
chains (gtsam-notes).
"""

from __future__ import annotations

import dataclasses

import gtsam
import numpy as np

from factors import keys
from fgtrack.smoother.batch import StretchResult, read_states
from fgtrack.smoother.initial import InitialGuess
from fgtrack.smoother.options import SmootherOptions
from fgtrack.smoother.problem import build_problem
from factors.calibration import read_params

_PER_SAMPLE = "xvhu"
_BLOCKED = "bce"  # bias blocks and earth-field knots: one variable for a run of samples
#: Weak priors on the first poses (rad, m): at the first steps the magnetometers
#: alone leave directions free (e.g. rotation about the magnet's moment), and
#: ISAM2's single Gauss-Newton step per update diverges along a free direction.
_START_SIGMA = np.array([0.2, 0.2, 0.2, 0.1, 0.1, 0.1])


def _sample_of(key: int, starts: dict) -> int:
    """First sample that involves ``key``; ``starts[c][j]`` is the first sample of block j of symbol c."""
    s = gtsam.Symbol(key)
    c = chr(s.chr())
    if c in _PER_SAMPLE:
        return int(s.index())
    if c in _BLOCKED:
        return int(starts[c][s.index()])
    return 0  # calibration


def _extrapolate(est: gtsam.Values, guess: gtsam.Values, key_prev: int, key: int):
    """Initial value of ``key`` = estimate at ``key_prev`` moved by the guess's change."""
    c = chr(gtsam.Symbol(key).chr())
    if c in "xh":
        step = guess.atPose3(key_prev).between(guess.atPose3(key))
        return est.atPose3(key_prev).compose(step)
    if c in "vu":
        return est.atVector(key_prev) + (guess.atVector(key) - guess.atVector(key_prev))
    if c in "bc":
        return est.atConstantBias(key_prev)
    if c == "e":
        return est.atVector(key_prev)
    raise KeyError(key)


def _insert(values: gtsam.Values, key: int, value) -> None:
    if isinstance(value, gtsam.Pose3):
        values.insert(key, value)
    elif isinstance(value, gtsam.imuBias.ConstantBias):
        values.insert(key, value)
    else:
        values.insert(key, np.asarray(value, dtype=float))


def smooth_fixed_lag(rec, guess: InitialGuess, options: SmootherOptions) -> StretchResult:
    """Fixed-lag smoothing of ``rec`` with ``options.lag`` seconds of lag.

    Parameters
    ----------
    rec : fgtrack.types.Recording
        With the selected magnetometers only.
    guess : InitialGuess
    options : SmootherOptions
        ``lag`` set.

    Returns
    -------
    StretchResult
        Each sample's estimate as it left the window.
    """
    # One incremental pass: no uncalibrated first stage (the weak start priors below keep it in its basin).
    problem = build_problem(rec, guess, dataclasses.replace(options, staged=False))
    n, t = rec.n, rec.time
    kfi = problem.keyframes.index
    # One update per keyframe: a sample's factors and variables enter with its keyframe (or the next one).
    step_of = np.searchsorted(kfi, np.arange(n), side="right") - 1
    first = lambda blocks: np.array([int(np.argmax(blocks == j)) for j in range(int(blocks[-1]) + 1)])
    starts = {"e": first(problem.knot), "b": first(problem.bias_block), "c": first(problem.bias_block)}
    n_steps = kfi.size
    step_factors = [[] for _ in range(n_steps)]
    for i in range(problem.graph.size()):
        f = problem.graph.at(i)
        step_factors[step_of[max(_sample_of(k, starts) for k in f.keys())]].append(f)
    step_keys = [[] for _ in range(n_steps)]
    global_keys = []
    for key in problem.values.keys():
        step_keys[step_of[_sample_of(key, starts)]].append(key)
        if chr(gtsam.Symbol(key).chr()) not in _PER_SAMPLE + _BLOCKED:
            global_keys.append(key)

    params = gtsam.ISAM2Params()
    params.setFactorization("QR")
    smoother = gtsam.IncrementalFixedLagSmoother(float(options.lag), params)
    for kp in (keys.trunk_pose(0), keys.hand_pose(0)):
        step_factors[0].append(gtsam.PriorFactorPose3(kp, problem.values.atPose3(kp),
                                                      gtsam.noiseModel.Diagonal.Sigmas(_START_SIGMA)))
    recorded = gtsam.Values()
    done = 0
    estimate = problem.values  # guess for step 0
    for q, k in enumerate(kfi):
        graph = gtsam.NonlinearFactorGraph()
        for f in step_factors[q]:
            graph.add(f)
        new = gtsam.Values()
        stamps = {}
        for key in step_keys[q]:
            s = gtsam.Symbol(key)
            c = chr(s.chr())
            if k == 0 or c not in _PER_SAMPLE + _BLOCKED:
                value = _value(problem.values, key)
            else:
                prev = gtsam.Symbol(c, int(kfi[q - 1]) if c in _PER_SAMPLE else s.index() - 1).key()
                value = _extrapolate(estimate, problem.values, prev, key)
            _insert(new, key, value)
            stamps[key] = float(t[k])
        j = int(problem.bias_block[k])
        for key in global_keys + [keys.earth_field(int(problem.knot[k])), keys.trunk_bias(j), keys.hand_bias(j)]:
            stamps[key] = float(t[k])  # still in use: keep in the window
        try:
            smoother.update(graph, new, stamps)
            estimate = smoother.calculateEstimate()
        except RuntimeError as exc:
            raise RuntimeError(f"fixed-lag update at sample {k}: {exc}") from None
        # Record the keyframes the next update will marginalise (older than its time minus the lag).
        t_next = t[kfi[q + 1]] if q + 1 < n_steps else np.inf
        while done < n_steps and t[kfi[done]] <= t_next - options.lag + 1e-9:
            _record(recorded, estimate, done, problem)
            done += 1
    while done < n_steps:
        _record(recorded, estimate, done, problem)
        done += 1
    for key in global_keys:
        recorded.insert(key, _value(estimate, key))
    states = read_states(recorded, problem, rec, n)
    info = dict(iterations=n_steps, initial_cost=float("nan"), final_cost=float("nan"), converged=True, solver="isam2-qr",
                n_factors=problem.n_factors, n_variables=problem.values.size(),
                **{f"factors_{k}": v for k, v in problem.counts.items()})
    return StretchResult(params=read_params(recorded, rec.setup, problem.layout), info=info, **states)


def _value(values: gtsam.Values, key: int):
    c = chr(gtsam.Symbol(key).chr())
    if c in "xh":
        return values.atPose3(key)
    if c in "bc":
        return values.atConstantBias(key)
    return values.atVector(key)


def _record(out: gtsam.Values, estimate: gtsam.Values, q: int, problem) -> None:
    """Copy keyframe q's states and (once) the earth-field knots and bias block of its samples into ``out``."""
    kfi = problem.keyframes.index
    k = int(kfi[q])
    for f in (keys.trunk_pose, keys.trunk_vel, keys.hand_pose, keys.hand_vel):
        _insert(out, f(k), _value(estimate, f(k)))
    j = int(problem.bias_block[k])
    end = int(kfi[q + 1]) if q + 1 < kfi.size else k + 1
    for key in ([keys.earth_field(int(e)) for e in np.unique(problem.knot[k:end])]
                + [keys.trunk_bias(j), keys.hand_bias(j)]):
        if not out.exists(key):
            _insert(out, key, _value(estimate, key))
