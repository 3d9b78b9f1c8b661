"""One factor for all magnetometers of a sample (residual 3L).

Variables, in key order: trunk pose x(k), hand pose h(k), earth field e(j) (2-D:
``B_g = (e_0, 0, e_1)``, the heading gauge of the format built in), and
the calibration variables of the layout (:mod:`factors.calibration`): moment
scale s0, magnet offset m0, positions p(l), then maps a(l), for the
magnetometers that have a valid reading at that sample.

A sample between keyframes (:class:`factors.relative.SamplePrediction`) has
no variables of its own: its trunk and hand poses are predicted from keyframe
i's by the preintegrated IMU deltas (:func:`factors.relative.predict_state`),
and its variables are x(i), h(i), v(i), u(i), e(j), then the calibration
variables; the Jacobians chain through the prediction.

The physics is :func:`fgtrack.models.magnetic.magnetometer_model`; this module
only converts the two global poses into the relative state
(:func:`factors.relative.relative_pose`) and chain-rules the Jacobians.
One 3L-dimensional factor is about 2x cheaper than L three-dimensional ones.
"""

from __future__ import annotations

import copy

import gtsam
import numpy as np

from factors import keys
from factors.calibration import CalibrationLayout
from factors.relative import SamplePrediction, predict_state, predicted_poses, relative_pose, relative_pose_arrays
from fgtrack.models.magnetic import MagneticParams, magnetometer_model

_EYE3 = np.eye(3)
_XZ = [0, 2]


def earth_field_3d(e: np.ndarray) -> np.ndarray:
    """B_g (..., 3) from the 2-D earth-field variable (..., 2) = (B_x, B_z); B_y = 0 by the format's gauge."""
    e = np.asarray(e, dtype=float)
    out = np.zeros(e.shape[:-1] + (3,))
    out[..., 0], out[..., 2] = e[..., 0], e[..., 1]
    return out


#: Sigma multiplier of an axis left out of a factor (e.g. saturated): its residual then weighs nothing.
UNUSED_AXIS_SCALE = 1e6


def magnetometer_noise(sigma: np.ndarray, huber_k: float | None, axes: np.ndarray | None = None):
    """Diagonal noise of per-magnetometer sigma (L,) on 3 axes each, Huber-robust if ``huber_k``.

    The Huber weight is per component (``Scalar`` reweighting) so that one bad
    axis does not discount the whole sample and ``k`` keeps its meaning in sigmas.
    ``axes`` (L, 3) bool: the axes to use; the others (e.g. saturated) get
    ``UNUSED_AXIS_SCALE`` times their sigma, so the factor keeps its shape.
    """
    s = np.repeat(np.asarray(sigma, dtype=float), 3)
    if axes is not None:
        s = np.where(np.asarray(axes, dtype=bool).reshape(-1), s, s * UNUSED_AXIS_SCALE)
    base = gtsam.noiseModel.Diagonal.Sigmas(s)
    if not huber_k:
        return base
    huber = gtsam.noiseModel.mEstimator.Huber.Create(
        float(huber_k), gtsam.noiseModel.mEstimator.Base.ReweightScheme.Scalar)
    return gtsam.noiseModel.Robust.Create(huber, base)


def magnetometer_keys(k: int, j: int, mags, layout: CalibrationLayout, keyframe: int | None = None) -> list[int]:
    """The factor's keys: x(k), h(k), e(j), then the calibration keys of ``mags``.

    With ``keyframe`` i (a sample predicted from keyframe i): x(i), h(i), v(i), u(i), e(j), calibration.
    """
    if keyframe is None:
        out = [keys.trunk_pose(k), keys.hand_pose(k), keys.earth_field(j)]
    else:
        i = keyframe
        out = [keys.trunk_pose(i), keys.hand_pose(i), keys.trunk_vel(i), keys.hand_vel(i), keys.earth_field(j)]
    if layout.scale:
        out.append(keys.MOMENT_SCALE)
    if layout.magnet:
        out.append(keys.MAGNET_OFFSET)
    if layout.positions:
        out += [keys.mag_position(l) for l in mags]
    if layout.maps:
        out += [keys.mag_calibration(l) for l in mags]
    return out


def _direct_error(k: int, j: int, y: np.ndarray, mags, params: MagneticParams, layout: CalibrationLayout,
                  pred: SamplePrediction | None = None):
    """The error function ``(values, H) -> residual`` of one sample's factor, computed on its own."""
    mags = [int(l) for l in mags]
    sub = copy.deepcopy(params.subset(mags))  # mutated in place by the callback
    y_flat = np.asarray(y, dtype=float).reshape(-1)
    n = y_flat.size
    lay = layout
    i = k if pred is None else pred.keyframe
    k_trunk, k_hand, k_field = keys.trunk_pose(i), keys.hand_pose(i), keys.earth_field(j)
    k_vb, k_vt = keys.trunk_vel(i), keys.hand_vel(i)
    k_pos = [keys.mag_position(l) for l in mags]
    k_map = [keys.mag_calibration(l) for l in mags]
    first_cal = 3 if pred is None else 5

    def error(values, H):
        if lay.scale:
            sub.moment_scale = values.atVector(keys.MOMENT_SCALE)[0]
        if lay.magnet:
            sub.magnet_position = values.atVector(keys.MAGNET_OFFSET)
        if lay.positions:
            sub.mag_position = np.stack([values.atVector(kp) for kp in k_pos])
        if lay.maps:
            sub.calibration = _EYE3 + np.stack([values.atVector(ka).reshape(3, 3) for ka in k_map])
        want = H is not None
        if pred is None:
            rel = relative_pose(values.atPose3(k_trunk), values.atPose3(k_hand), want)
        else:
            poses = predicted_poses(values, pred, k_trunk, k_hand, k_vb, k_vt, want)
            if want:
                poses, (D_b, D_vb, D_t, D_vt) = poses
            rel = relative_pose_arrays(*poses, want)
        out = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, earth_field_3d(values.atVector(k_field)), sub,
                                 jacobians=want)
        if not want:
            return out.reshape(-1) - y_flat
        y_hat, jac = out
        J_p = jac.p_tb.reshape(n, 3)
        J_bt = jac.theta_bt.reshape(n, 3)
        H_trunk = J_p @ rel.dp_trunk + J_bt @ rel.dbt_trunk + jac.theta_gb.reshape(n, 3) @ rel.dgb_trunk
        H_hand = J_p @ rel.dp_hand + J_bt @ rel.dbt_hand
        if pred is None:
            H[0], H[1] = H_trunk, H_hand
        else:
            H[0], H[1], H[2], H[3] = H_trunk @ D_b, H_hand @ D_t, H_trunk @ D_vb, H_hand @ D_vt
        H[first_cal - 1] = jac.earth_field.reshape(n, 3)[:, _XZ]
        _calibration_blocks(H, first_cal, lay, n, jac.moment_scale.reshape(n, 1), jac.magnet_position.reshape(n, 3),
                            jac.mag_position, jac.calibration)
        return y_hat.reshape(-1) - y_flat

    return error


def _calibration_blocks(H, i: int, lay: CalibrationLayout, n: int, J_s, J_m, J_pos, J_cal) -> None:
    """Fill H[i:] with the calibration blocks in key order; J_pos (Lv, 3, 3), J_cal (Lv, 3, 9) per valid mag."""
    if lay.scale:
        H[i] = J_s
        i += 1
    if lay.magnet:
        H[i] = J_m
        i += 1
    for on, J, d in ((lay.positions, J_pos, 3), (lay.maps, J_cal, 9)):
        if not on:
            continue
        for a in range(J.shape[0]):  # y_l depends on magnetometer l's own parameters only
            block = np.zeros((n, d))
            block[3 * a:3 * a + 3] = J[a]
            H[i] = block
            i += 1


def magnetometer_factor(k: int, j: int, y: np.ndarray, mags, params: MagneticParams,
                        layout: CalibrationLayout, noise, pred: SamplePrediction | None = None) -> gtsam.CustomFactor:
    """Factor of the readings ``y`` of magnetometers ``mags`` at sample ``k``.

    Parameters
    ----------
    k : int
        Sample (keyframe) index.
    j : int
        Index of the earth-field knot the sample uses.
    y : (Lv, 3) array, unit of /mag
        Readings of the valid magnetometers ``mags`` (Lv of them), each in its frame.
    mags : sequence of int
        Indices (into the full setup) of those magnetometers.
    params : MagneticParams
        Parameters of ALL magnetometers; those not in ``layout`` stay fixed.
    layout : CalibrationLayout
        Which calibration variables exist.
    noise : gtsam.noiseModel.Base
        3*Lv-dimensional, e.g. from :func:`magnetometer_noise`.
    pred : SamplePrediction, optional
        Sample ``k`` is not a keyframe: its poses are predicted from keyframe ``pred.keyframe``.

    Returns
    -------
    gtsam.CustomFactor
        Error ``h(x) - y`` (3*Lv,).
    """
    error = _direct_error(k, j, y, mags, params, layout, pred)
    return gtsam.CustomFactor(noise, magnetometer_keys(k, j, mags, layout, None if pred is None else pred.keyframe),
                              lambda this, v, H: error(v, H))


class MagnetometerBatch:
    """All magnetometer factors of one problem, evaluated together in one vectorised model call.

    A Python factor spends about 60-250 us per call in numpy overhead;
    evaluating :func:`magnetometer_model` once for all samples and letting each
    factor's callback look its rows up costs a few us per factor. The
    optimiser calls :meth:`prepare` with the Values it is about to linearise
    (or evaluate) and :meth:`clear` afterwards. Without a prepared cache, or
    when the poses in the callback's Values are not the prepared ones, a factor
    computes its own value exactly as :func:`magnetometer_factor` does: same
    model, same chain rule, so both paths agree (tested).

    Parameters
    ----------
    params : MagneticParams
        Parameters of all L magnetometers (those not estimated stay at these values).
    layout : CalibrationLayout
    """

    def __init__(self, params: MagneticParams, layout: CalibrationLayout):
        self.params = copy.deepcopy(params)
        self.layout = layout
        self._k, self._j = [], []
        self._mags, self._y = [], []
        self._i = []        # keyframe whose variables each factor uses (= k at a keyframe)
        self._pred = []     # SamplePrediction or None per factor
        self._stacked = None
        self._cache = None
        #: (N, L) per-magnetometer sigma the factors were built with (set by the problem builder), or None.
        self.sigma = None

    def __len__(self) -> int:
        return len(self._k)

    def add(self, k: int, j: int, y: np.ndarray, mags, noise, pred: SamplePrediction | None = None
            ) -> gtsam.CustomFactor:
        """The factor of sample ``k`` (arguments as :func:`magnetometer_factor`), served by this batch."""
        i = len(self._k)
        mags = np.array([int(l) for l in mags])
        kf = k if pred is None else int(pred.keyframe)
        self._k.append(k)
        self._j.append(j)
        self._i.append(kf)
        self._pred.append(pred)
        self._mags.append(mags)
        self._y.append(np.asarray(y, dtype=float).reshape(-1, 3))
        direct = _direct_error(k, j, y, mags, self.params, self.layout, pred)
        y_flat = np.asarray(y, dtype=float).reshape(-1)
        rows = (3 * mags[:, None] + np.arange(3)).reshape(-1)
        n = rows.size
        k_trunk, k_hand, k_vt = keys.trunk_pose(kf), keys.hand_pose(kf), keys.hand_vel(kf)
        lay = self.layout
        predicted = pred is not None

        def error(this, values, H):
            c = self._cache
            if c is None or (H is not None and "H_trunk" not in c) or not (
                    np.array_equal(values.atPose3(k_hand).translation(), c["p_t"][i])
                    and np.array_equal(values.atPose3(k_trunk).translation(), c["p_b"][i])
                    and (not predicted or np.array_equal(values.atVector(k_vt), c["v_t"][i]))):
                return direct(values, H)
            if H is not None:
                H[0] = c["H_trunk"][i, rows]
                H[1] = c["H_hand"][i, rows]
                if predicted:
                    H[2] = c["H_vb"][i, rows]
                    H[3] = c["H_vt"][i, rows]
                first = 5 if predicted else 3
                H[first - 1] = c["H_B"][i, rows]
                _calibration_blocks(H, first, lay, n, c["J_s"][i, rows], c["J_m"][i, rows],
                                    c["J_pos"][i, mags], c["J_cal"][i, mags])
            return c["y"][i, rows] - y_flat

        return gtsam.CustomFactor(noise, magnetometer_keys(k, j, mags, lay, kf if predicted else None), error)

    def _deltas(self):
        """Stacked prediction deltas of all factors (identity at keyframes), computed once."""
        if self._stacked is None or self._stacked[0].shape[0] != len(self._k):
            N = len(self._k)
            dt = np.zeros(N)
            d = {u: (np.tile(_EYE3, (N, 1, 1)), np.zeros((N, 3)), np.zeros((N, 3))) for u in ("trunk", "hand")}
            g = np.zeros(3)
            for a, pr in enumerate(self._pred):
                if pr is None:
                    continue
                dt[a] = pr.dt
                g = pr.gravity
                for u in ("trunk", "hand"):
                    for arr, val in zip(d[u], getattr(pr, u)):
                        arr[a] = val
            self._stacked = (dt, d["trunk"], d["hand"], g)
        return self._stacked

    def prepare(self, values: gtsam.Values, jacobians: bool) -> None:
        """Evaluate every factor's prediction (and Jacobians) at ``values``."""
        if not self._k:
            return
        lay, p = self.layout, self.params
        L = p.n_mag
        if lay.scale:
            p.moment_scale = values.atVector(keys.MOMENT_SCALE)[0]
        if lay.magnet:
            p.magnet_position = values.atVector(keys.MAGNET_OFFSET)
        if lay.positions:
            p.mag_position = np.stack([values.atVector(keys.mag_position(l)) for l in range(L)])
        if lay.maps:
            p.calibration = _EYE3 + np.stack([values.atVector(keys.mag_calibration(l)).reshape(3, 3)
                                              for l in range(L)])
        trunks = [values.atPose3(keys.trunk_pose(k)) for k in self._i]
        hands = [values.atPose3(keys.hand_pose(k)) for k in self._i]
        p_b = np.stack([x.translation() for x in trunks])
        p_t = np.stack([x.translation() for x in hands])
        fields = {j: values.atVector(keys.earth_field(j)) for j in set(self._j)}
        B = earth_field_3d(np.stack([fields[j] for j in self._j]))
        R_gb = np.stack([x.rotation().matrix() for x in trunks])
        R_gt = np.stack([x.rotation().matrix() for x in hands])
        cache = dict(p_b=p_b, p_t=p_t)
        any_pred = any(pr is not None for pr in self._pred)
        if any_pred:
            dt, d_b, d_t, g = self._deltas()
            # A keyframe's own factor does not involve its velocities (dt = 0): zeros stand in.
            zero = np.zeros(3)
            v_b = np.stack([zero if pr is None else values.atVector(keys.trunk_vel(k))
                            for k, pr in zip(self._i, self._pred)])
            v_t = np.stack([zero if pr is None else values.atVector(keys.hand_vel(k))
                            for k, pr in zip(self._i, self._pred)])
            cache["v_t"] = v_t
            pb = predict_state(R_gb, p_b, v_b, dt, *d_b, g, jacobians)
            pt = predict_state(R_gt, p_t, v_t, dt, *d_t, g, jacobians)
            rel = relative_pose_arrays(pb[0], pb[1], pt[0], pt[1], jacobians)
        else:
            rel = relative_pose_arrays(R_gb, p_b, R_gt, p_t, jacobians)
        out = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, B, p, jacobians=jacobians)
        N, n = len(self._k), 3 * L
        if not jacobians:
            cache["y"] = out.reshape(N, n)
            self._cache = cache
            return
        y_hat, jac = out
        J_p, J_bt = jac.p_tb.reshape(N, n, 3), jac.theta_bt.reshape(N, n, 3)
        H_trunk = J_p @ rel.dp_trunk + J_bt @ rel.dbt_trunk + jac.theta_gb.reshape(N, n, 3) @ rel.dgb_trunk
        H_hand = J_p @ rel.dp_hand + J_bt @ rel.dbt_hand
        if any_pred:
            cache.update(H_vb=H_trunk @ pb[4], H_vt=H_hand @ pt[4])
            H_trunk, H_hand = H_trunk @ pb[3], H_hand @ pt[3]
        cache.update(
            y=y_hat.reshape(N, n), H_trunk=H_trunk, H_hand=H_hand,
            H_B=jac.earth_field.reshape(N, n, 3)[..., _XZ],
            J_s=jac.moment_scale.reshape(N, n, 1), J_m=jac.magnet_position.reshape(N, n, 3),
            J_pos=jac.mag_position, J_cal=jac.calibration,
        )
        self._cache = cache

    def residuals(self, values: gtsam.Values, n: int) -> np.ndarray:
        """(n, L, 3) residuals ``h(x) - y`` of every factor's magnetometers at ``values``; NaN where none."""
        out = np.full((n, self.params.n_mag, 3), np.nan)
        if not self._k:
            return out
        self.prepare(values, False)
        try:
            y_hat = self._cache["y"].reshape(len(self._k), self.params.n_mag, 3)
            for i, (k, mags, y) in enumerate(zip(self._k, self._mags, self._y)):
                out[k, mags] = y_hat[i, mags] - y
        finally:
            self.clear()
        return out

    def clear(self) -> None:
        """Drop the prepared values (callbacks compute on their own again)."""
        self._cache = None
