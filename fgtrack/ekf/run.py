"""Running the filter over a recording: the compiled loop, the Python events, the estimate."""

from __future__ import annotations

import numpy as np

from fgtrack.ekf.filter import ErrorStateEkf
from fgtrack.ekf.layout import B_G, BA_T, BG_B, BG_T, P_TB, V_TB
from fgtrack.ekf.loop import Outputs, record, run_until_event
from fgtrack.ekf.options import EkfOptions
from fgtrack.ekf.state import MAG_UNUSED
from fgtrack.rotations import rot_to_quat
from fgtrack.types import Estimate, Extra, Recording


def run_ekf(recording: Recording, options: EkfOptions | None = None, progress=None) -> Estimate:
    """Run the causal EKF over a recording.

    Parameters
    ----------
    recording : Recording
    options : EkfOptions, optional
    progress : callable, optional
        ``progress(n)``: told of every ``n`` samples filtered (e.g. a progress bar's ``update``).

    Returns
    -------
    Estimate
        ``method="ekf"``; one finite row per sample: ``p_tb``, ``v_tb`` (N, 3),
        ``q_bt``, ``q_gb`` (N, 4), ``earth_field`` (N, 3), ``cov_p_tb``
        (N, 3, 3). ``extra`` (names of :class:`fgtrack.types.Extra` where they are shared):
        ``bias/target_gyr``, ``bias/target_acc``,
        ``bias/base_gyr`` (N, 3); ``cov_diag`` (N, n) the error-state
        variances (n = 24, plus 9 L + 1 with ``calibrate`` and 3 + 3 L more with ``geometry``,
        :mod:`fgtrack.ekf.layout`; it and
        ``cov_p_tb`` are views of one buffer); ``mag_status`` (N, L) int8 (0 unused, 1 accepted,
        2 rejected, 3 inflated), ``mag_nis`` (N, L) the normalised innovation
        squared of each magnetometer (-1 where unused); ``mag_disturbed``
        (N, L) int8: 1 where that magnetometer failed its gate while the others
        agreed with the state (a local disturbance: rejected, not re-admitted
        by the recovery rule);
        ``acc_mode`` (N,) int8 (0 none, 1 inclination, 2 relative model);
        ``zupt``, ``still_base``, ``still_target`` (N,) int8; ``lost`` (N,) int8
        (no position fix: start out of reach or with one magnetometer, before the magnet was
        located; the position is then held); ``acquiring`` (N,) int8 (a bank of hypotheses,
        :mod:`fgtrack.acquisition`, ran through the sample);
        ``visible`` (N,) int8 (the magnet's field showed in the readings); with ``calibrate``,
        ``calibration/mag_gain`` (L, 3, 3) and ``calibration/moment_scale`` () at the last sample,
        and ``moment_scale_series`` (N,); with ``geometry="estimate"`` also
        ``calibration/magnet_position`` (3,) and ``calibration/mag_position`` (L, 3). ``attrs``: ``kinematics``,
        ``magnet_found_at_start`` (0/1), ``calibration_restarts`` (how often a
        calibration far outside its prior was restarted and the magnet located
        afresh, :func:`fgtrack.ekf.recovery.restart_calibration`),
        ``acquisition_banks`` (banks of hypotheses run, :mod:`fgtrack.acquisition`) and
        ``acquisition_banks_adopted`` (those whose winner replaced the filter's own state),
        ``mag_noise_uT_max``, ``magnetometers``.

    Raises
    ------
    InputError
        For bad options (e.g. a magnetometer index out of range).
    """
    options = options or EkfOptions()
    options.validate(recording.setup.n_mag)
    rec = recording
    if options.magnetometers is not None:
        rec = recording.select_magnetometers([int(m) for m in options.magnetometers])
    return _run(ErrorStateEkf(rec, options), rec, progress)


#: Samples per stretch of the compiled loop when progress is reported.
PROGRESS_STRIDE = 2000


def _outputs(ekf: ErrorStateEkf, n: int) -> Outputs:
    L, nx = ekf.L, ekf.layout.n
    # the state entries written out per sample: p, v, B_g, the three biases (and the moment scale)
    cols = np.r_[P_TB, V_TB, B_G.start:BA_T.stop, BG_B, ekf.layout.moment_scale if ekf.layout.calibrate else []]
    return Outputs(x=np.empty((n, len(cols))), cols=cols.astype(np.int64), R=np.empty((n, 2, 3, 3)),
                   P=np.empty((n, nx + 9)), status=np.empty((n, L), dtype=np.int8), nis=np.empty((n, L)),
                   disturbed=np.empty((n, L), dtype=np.int8), acc_mode=np.empty(n, dtype=np.int8),
                   zupt=np.empty(n, dtype=np.int8), lost=np.empty(n, dtype=np.int8))


def _run(ekf: ErrorStateEkf, rec: Recording, progress=None) -> Estimate:
    """The loop over the samples: compiled, but for the samples whose update needs Python.

    ``progress(n)`` (optional) is told of every ``n`` samples done.

    Memory: the output arrays, preallocated, plus a constant.
    """
    n, L, nx = rec.n, ekf.L, ekf.layout.n
    out = _outputs(ekf, n)
    data, state = ekf.inputs.data, ekf.state
    acquiring = np.zeros(n, dtype=np.int8)        # a bank of hypotheses ran through the sample
    k = 0
    while k < n:
        # in stretches, so that a progress report sees the filter move
        stop = min(n, k + PROGRESS_STRIDE) if progress is not None else n
        model = ekf.model                # its calibration check may be switched off on the way
        k_next = run_until_event(model, data, ekf.state, out, k, stop)
        if k_next == stop:
            if progress is not None:
                progress(stop - k)
            k = stop
            continue
        banking = ekf.bank is not None
        ekf.update(k_next)               # its time update is done
        acquiring[k_next] = banking or ekf.bank is not None
        record(model, ekf.state, out, k_next)
        if progress is not None:
            progress(k_next + 1 - k)
        k = k_next + 1
    del state
    status, nis = out.status, out.nis
    nis[status == MAG_UNUSED] = -1.0
    x = out.x
    col = {name: np.flatnonzero(np.isin(out.cols, np.arange(sl.start, sl.stop))) for name, sl in
           (("p", P_TB), ("v", V_TB), ("B_g", B_G), ("b_gt", BG_T), ("b_at", BA_T), ("b_gb", BG_B),
            ("s", ekf.layout.moment_scale))}
    # views of one buffer: no copies of the largest outputs
    out_cov, cov_p = out.P[:, :nx], out.P[:, nx:].reshape(n, 3, 3)
    inp = ekf.inputs
    extra = {
        Extra.BIAS_TARGET_GYR: x[:, col["b_gt"]], Extra.BIAS_TARGET_ACC: x[:, col["b_at"]],
        Extra.BIAS_BASE_GYR: x[:, col["b_gb"]],
        "cov_diag": out_cov, "mag_status": status, "mag_nis": nis, Extra.MAG_DISTURBED: out.disturbed,
        "acc_mode": out.acc_mode, "zupt": out.zupt, Extra.LOST: out.lost, "acquiring": acquiring,
        "visible": data.visible.astype(np.int8),
        "still_base": inp.still_b.astype(np.int8), "still_target": inp.still_t.astype(np.int8),
    }
    if ekf.layout.calibrate:
        # at the last sample (a causal estimate); the moment scale's course over time as well
        extra[Extra.CALIBRATION + "mag_gain"] = ekf.x[ekf.layout.cal].reshape(L, 3, 3).copy()
        extra[Extra.CALIBRATION + "moment_scale"] = np.array(x[-1, col["s"][0]])
        extra["moment_scale_series"] = x[:, col["s"][0]]
        if ekf.layout.has_geometry and not ekf.model.geo_consider:
            params = ekf.params
            extra[Extra.CALIBRATION + "magnet_position"] = params.magnet_position.copy()
            extra[Extra.CALIBRATION + "mag_position"] = params.mag_position.copy()
    floor_max = max(float(np.max(data.noise_floor_sq, initial=0.0)),
                    (ekf.options.noise.mag_noise_uT * ekf.unit_per_uT) ** 2)
    return Estimate(
        time=np.asarray(rec.time, dtype=float), p_tb=x[:, col["p"]], v_tb=x[:, col["v"]],
        q_bt=rot_to_quat(out.R[:, 0]), q_gb=rot_to_quat(out.R[:, 1]), method="ekf",
        earth_field=x[:, col["B_g"]], cov_p_tb=cov_p, extra=extra,
        attrs={"kinematics": ekf.options.kinematics, "magnet_found_at_start": int(ekf.init.magnet_found),
               "calibration_restarts": int(ekf.n_calibration_restarts),
               "acquisition_banks": int(ekf.n_banks), "acquisition_banks_adopted": int(ekf.n_banks_adopted),
               "mag_noise_uT_max": float(np.sqrt(floor_max)) / ekf.unit_per_uT,
               "magnetometers": ",".join(str(m) for m in (ekf.options.magnetometers or range(rec.setup.n_mag)))},
    )
