"""``run_smoother``: options and input checks, initial guess, windows, the Estimate."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from fgtrack.errors import InputError
from fgtrack.models.noise import measured_mag_noise
from fgtrack.smoother.batch import StretchResult, smooth_stretch
from fgtrack.smoother.calibration import calibration_extra, check_mode
from fgtrack.smoother.fixed_lag import first_window, smooth_fixed_lag
from fgtrack.smoother.gaps import bridge_total_gaps
from fgtrack.smoother.initial import InitialGuess, from_estimate
from fgtrack.smoother.options import SmootherOptions
from fgtrack.types import Estimate, Extra, Recording


def _check_options(rec: Recording, options: SmootherOptions) -> None:
    check_mode(options.calibrate)
    if options.magnetometers is not None:
        bad = [l for l in options.magnetometers if not 0 <= int(l) < rec.setup.n_mag]
        if bad or len(set(options.magnetometers)) != len(options.magnetometers) or not options.magnetometers:
            raise InputError(f"magnetometers: {options.magnetometers}, expected distinct indices in "
                             f"0..{rec.setup.n_mag - 1}")
    if options.lag is not None and not options.lag > 0:
        raise InputError(f"lag: {options.lag}, expected a positive number of seconds")
    if options.lag is not None and options.lag_step is not None and not 0 < options.lag_step <= options.lag:
        raise InputError(f"lag_step: {options.lag_step}, expected 0 < lag_step <= lag ({options.lag} s)")
    if not (np.isfinite(options.lag_margin) and options.lag_margin >= 0):
        raise InputError(f"lag_margin: {options.lag_margin!r}, expected a number of seconds >= 0")
    k = options.keyframe_spacing
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)) or k < 1:
        raise InputError(f"keyframe_spacing: {k!r}, expected an integer >= 1 (samples per keyframe)")
    if options.substeps < 1:
        raise InputError(f"substeps: {options.substeps}, expected >= 1")
    for name in ("zupt_correlation_time", "relative_correlation_time"):
        tau = getattr(options, name)
        if not (np.isfinite(tau) and tau >= 0):
            raise InputError(f"{name}: {tau!r}, expected a number of seconds >= 0")
    if not 0 <= options.overlap < options.window:
        raise InputError(f"overlap: {options.overlap} s, expected 0 <= overlap < window ({options.window} s)")
    if rec.n < 2 * options.glrt.window:
        raise InputError(f"/time: {rec.n} samples, the smoother needs at least {2 * options.glrt.window}")


def slice_recording(rec: Recording, k0: int, k1: int) -> Recording:
    """Samples ``k0:k1`` of a recording (no reference)."""
    return Recording(time=rec.time[k0:k1], base_acc=rec.base_acc[k0:k1], base_gyr=rec.base_gyr[k0:k1],
                     target_acc=rec.target_acc[k0:k1], target_gyr=rec.target_gyr[k0:k1], mag=rec.mag[k0:k1],
                     setup=rec.setup, reference=None, attrs=dict(rec.attrs))


def windows(time: np.ndarray, length: float, overlap: float) -> list[tuple[int, int, int, int]]:
    """Overlapping windows covering ``time``: (k0, k1, own0, own1) sample ranges.

    Each window ``k0:k1`` is about ``length`` seconds; window i owns the samples
    ``own0:own1`` from the middle of its overlap with the previous window to the
    middle of the next one, away from both edges where a smoother is weakest.
    A recording no longer than ``length + overlap`` is one window.
    """
    t = time - time[0]
    n = t.size
    if t[-1] <= length + overlap:
        return [(0, n, 0, n)]
    step = length - overlap
    starts = [0.0]
    while starts[-1] + length + overlap < t[-1]:
        starts.append(starts[-1] + step)
    idx = lambda s: int(np.searchsorted(t, s))
    out = []
    for i, s in enumerate(starts):
        k0 = idx(s)
        k1 = n if i == len(starts) - 1 else idx(s + length)
        own0 = 0 if i == 0 else idx(s + overlap / 2)
        own1 = n if i == len(starts) - 1 else idx(starts[i + 1] + overlap / 2)
        out.append((k0, k1, own0, own1))
    return out


def _initial_guess(rec: Recording, initial) -> InitialGuess:
    if initial is None:
        from fgtrack.ekf import run_ekf  # the causal estimate: the smoother's starting point
        initial = run_ekf(rec)
    if isinstance(initial, InitialGuess):
        return initial
    if np.shape(initial.p_tb)[0] != rec.n:
        raise InputError(f"initial: {np.shape(initial.p_tb)[0]} samples, the recording has {rec.n}")
    return from_estimate(initial, rec.n)


def _combine(rec: Recording, parts: list[tuple[tuple, StretchResult]]) -> dict:
    n = rec.n
    fields = ("p_tb", "v_tb", "q_bt", "q_gb", "earth_field", "bias_base", "bias_target", "cov_p_tb",
              "mag_disturbed")
    out = {}
    for name in fields:
        if getattr(parts[0][1], name) is None:
            out[name] = None
            continue
        arr = np.empty((n,) + getattr(parts[0][1], name).shape[1:])
        for (k0, _, own0, own1), res in parts:
            arr[own0:own1] = getattr(res, name)[own0 - k0:own1 - k0]
        out[name] = arr
    return out


def _calibration(parts) -> dict:
    """Calibration of the windows (and its posterior sigma if computed), averaged with weights = samples owned."""
    w = np.array([own1 - own0 for (_, _, own0, own1), _ in parts], dtype=float)
    extras = [calibration_extra(res.params) for _, res in parts]
    if all(res.calibration_sigma for _, res in parts):
        for e, (_, res) in zip(extras, parts):
            e.update({Extra.CALIBRATION_SIGMA + k: v for k, v in res.calibration_sigma.items()})
    return {k: np.tensordot(w / w.sum(), np.stack([e[k] for e in extras]), axes=1) for k in extras[0]}


def run_smoother(recording: Recording, options: SmootherOptions | None = None, initial=None) -> Estimate:
    """Smooth a whole recording.

    Parameters
    ----------
    recording : Recording
    options : SmootherOptions, optional
        Defaults as documented there (full calibration, batch, no covariance).
    initial : Estimate or InitialGuess, optional
        Initial guess with one row per sample; default: :func:`fgtrack.ekf.run_ekf`.
        When ``options.magnetometers`` selects a subset, an Estimate made with
        any magnetometers will do (only its trajectory is used).

    Returns
    -------
    Estimate
        Method ``"smoother"``; extra: ``bias/{base,target}_{acc,gyr}`` (N, 3) and
        ``calibration/{moment_scale, magnet_position, mag_position, mag_gain}``
        (``mag_gain`` = the maps A_l, (L, 3, 3)); with ``options.covariance`` or
        ``options.calibration_covariance`` also ``calibration_sigma/...``, the
        posterior 1-sigma of those that were estimated (same shapes; per window and
        averaged like the estimates); ``gap_bridged`` (N,) bool where a total gap was
        bridged (:mod:`fgtrack.smoother.gaps`); attrs: iterations, costs, timings.

    Raises
    ------
    InputError
        Bad options or an initial guess of the wrong length.
    """
    options = dataclasses.replace(options) if options is not None else SmootherOptions()
    rec = recording
    _check_options(rec, options)
    if options.calibration_prior is not None:
        options.calibration_prior.check(recording.setup.n_mag)
    if options.magnetometers is not None:
        rec = rec.select_magnetometers([int(l) for l in options.magnetometers])
        if options.calibration_prior is not None:
            options.calibration_prior = options.calibration_prior.select([int(l) for l in options.magnetometers])
    # Offline, the whole recording measures the magnetometers' noise (noise.mag_noise_from_data); fixed-lag,
    # the first window's data (what is known when its estimates are given).
    unit_per_uT = 1.0 if rec.setup.mag_unit == "uT" else 1.0 / rec.setup.earth_field_uT
    mag = rec.mag if options.lag is None else rec.mag[:first_window(rec, options)[1]]
    options.noise = measured_mag_noise(options.noise, mag, unit_per_uT)
    t0 = time.perf_counter()
    guess = _initial_guess(rec, initial)
    t_init = time.perf_counter() - t0
    if options.lag is not None:
        parts = [((0, rec.n, 0, rec.n), smooth_fixed_lag(rec, guess, options))]
    else:
        parts = [(w, smooth_stretch(slice_recording(rec, w[0], w[1]), guess.slice(w[0], w[1]), options))
                 for w in windows(rec.time, options.window, options.overlap)]
    c = _combine(rec, parts)
    min_gap = np.inf if options.gap_bridge is None else options.gap_bridge
    c["p_tb"], c["v_tb"], bridged = bridge_total_gaps(rec, c["p_tb"], c["v_tb"], min_gap)
    extra = {
        Extra.BIAS_BASE_ACC: c["bias_base"][:, :3], Extra.BIAS_BASE_GYR: c["bias_base"][:, 3:],
        Extra.BIAS_TARGET_ACC: c["bias_target"][:, :3], Extra.BIAS_TARGET_GYR: c["bias_target"][:, 3:],
        **_calibration(parts),
    }
    if bridged.any():
        extra["gap_bridged"] = bridged
    if c["mag_disturbed"] is not None:
        extra[Extra.MAG_DISTURBED] = c["mag_disturbed"].astype(bool)
    infos = [res.info for _, res in parts]
    attrs = {
        "iterations": int(sum(i["iterations"] for i in infos)),
        "final_cost": float(sum(i["final_cost"] for i in infos)),
        "initial_cost": float(sum(i["initial_cost"] for i in infos)),
        "converged": bool(all(i["converged"] for i in infos)),
        "windows": len(parts),
        "qr_steps": int(sum(i.get("qr_steps", 0) for i in infos)),
        "initial_seconds": t_init,
        "smoother_seconds": time.perf_counter() - t0 - t_init,
        "calibrate": options.calibrate,
        "magnetometers": ",".join(map(str, options.magnetometers)) if options.magnetometers is not None
        else "all",
        "mode": "fixed-lag" if options.lag is not None else "batch",
        "mag_noise_uT": float(options.noise.mag_noise_uT),
        "calibration_prior": "carried over" if options.calibration_prior is not None else "setup",
        "keyframe_spacing": int(options.keyframe_spacing),
    }
    if options.lag is not None:
        attrs["lag"] = float(options.lag)
        attrs["lag_windows"] = int(infos[0]["windows"])
    for key in ("factors_magnetometer", "factors_keyframes", "factors_still_base", "factors_still_target", "factors_relative_rest"):
        attrs[key] = int(sum(i.get(key, 0) for i in infos))
    return Estimate(time=np.array(rec.time), p_tb=c["p_tb"], v_tb=c["v_tb"], q_bt=c["q_bt"], q_gb=c["q_gb"],
                    method="smoother", earth_field=c["earth_field"], cov_p_tb=c["cov_p_tb"], extra=extra,
                    attrs=attrs)
