"""One factor for all magnetometers of a sample (residual 3L).

Variables, in key order: trunk pose x(k), hand pose h(k), earth field e(j) (2-D:
``B_g = (e_0, 0, e_1)``, the heading gauge of the format built in), and
the calibration variables of the layout (:mod:`factors.calibration`): moment
scale s0, magnet offset m0, positions p(l), then maps a(l), for the
magnetometers that have a valid reading at that sample.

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
from factors.relative import relative_pose, relative_pose_arrays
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


def magnetometer_keys(k: int, j: int, mags, layout: CalibrationLayout) -> list[int]:
    """The factor's keys: x(k), h(k), e(j), then the calibration keys of ``mags``."""
    out = [keys.trunk_pose(k), keys.hand_pose(k), keys.earth_field(j)]
    if layout.scale:
        out.append(keys.MOMENT_SCALE)
    if layout.magnet:
        out.append(keys.MAGNET_OFFSET)
    if layout.positions:
        out += [keys.mag_position(l) for l in mags]
    if layout.maps:
        out += [keys.mag_calibration(l) for l in mags]
    return out


def _direct_error(k: int, j: int, y: np.ndarray, mags, params: MagneticParams, layout: CalibrationLayout):
    """The error function ``(values, H) -> residual`` of one sample's factor, computed on its own."""
    mags = [int(l) for l in mags]
    sub = copy.deepcopy(params.subset(mags))  # mutated in place by the callback
    y_flat = np.asarray(y, dtype=float).reshape(-1)
    n = y_flat.size
    lay = layout
    k_trunk, k_hand, k_field = keys.trunk_pose(k), keys.hand_pose(k), keys.earth_field(j)
    k_pos = [keys.mag_position(l) for l in mags]
    k_map = [keys.mag_calibration(l) for l in mags]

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
        rel = relative_pose(values.atPose3(k_trunk), values.atPose3(k_hand), want)
        out = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, earth_field_3d(values.atVector(k_field)), sub,
                                 jacobians=want)
        if not want:
            return out.reshape(-1) - y_flat
        y_hat, jac = out
        J_p = jac.p_tb.reshape(n, 3)
        J_bt = jac.theta_bt.reshape(n, 3)
        H[0] = J_p @ rel.dp_trunk + J_bt @ rel.dbt_trunk + jac.theta_gb.reshape(n, 3) @ rel.dgb_trunk
        H[1] = J_p @ rel.dp_hand + J_bt @ rel.dbt_hand
        H[2] = jac.earth_field.reshape(n, 3)[:, _XZ]
        _calibration_blocks(H, 3, lay, n, jac.moment_scale.reshape(n, 1), jac.magnet_position.reshape(n, 3),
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
                        layout: CalibrationLayout, noise) -> gtsam.CustomFactor:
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

    Returns
    -------
    gtsam.CustomFactor
        Error ``h(x) - y`` (3*Lv,).
    """
    error = _direct_error(k, j, y, mags, params, layout)
    return gtsam.CustomFactor(noise, magnetometer_keys(k, j, mags, layout), lambda this, v, H: error(v, H))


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
        self._cache = None
        #: (N, L) per-magnetometer sigma the factors were built with (set by the problem builder), or None.
        self.sigma = None

    def __len__(self) -> int:
        return len(self._k)

    def add(self, k: int, j: int, y: np.ndarray, mags, noise) -> gtsam.CustomFactor:
        """The factor of sample ``k`` (arguments as :func:`magnetometer_factor`), served by this batch."""
        i = len(self._k)
        mags = np.array([int(l) for l in mags])
        self._k.append(k)
        self._j.append(j)
        self._mags.append(mags)
        self._y.append(np.asarray(y, dtype=float).reshape(-1, 3))
        direct = _direct_error(k, j, y, mags, self.params, self.layout)
        y_flat = np.asarray(y, dtype=float).reshape(-1)
        rows = (3 * mags[:, None] + np.arange(3)).reshape(-1)
        n = rows.size
        k_trunk, k_hand = keys.trunk_pose(k), keys.hand_pose(k)
        lay = self.layout

        def error(this, values, H):
            c = self._cache
            if c is None or (H is not None and "H_trunk" not in c) or not (
                    np.array_equal(values.atPose3(k_hand).translation(), c["p_t"][i])
                    and np.array_equal(values.atPose3(k_trunk).translation(), c["p_b"][i])):
                return direct(values, H)
            if H is not None:
                H[0] = c["H_trunk"][i, rows]
                H[1] = c["H_hand"][i, rows]
                H[2] = c["H_B"][i, rows]
                _calibration_blocks(H, 3, lay, n, c["J_s"][i, rows], c["J_m"][i, rows],
                                    c["J_pos"][i, mags], c["J_cal"][i, mags])
            return c["y"][i, rows] - y_flat

        return gtsam.CustomFactor(noise, magnetometer_keys(k, j, mags, lay), error)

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
        trunks = [values.atPose3(keys.trunk_pose(k)) for k in self._k]
        hands = [values.atPose3(keys.hand_pose(k)) for k in self._k]
        p_b = np.stack([x.translation() for x in trunks])
        p_t = np.stack([x.translation() for x in hands])
        fields = {j: values.atVector(keys.earth_field(j)) for j in set(self._j)}
        B = earth_field_3d(np.stack([fields[j] for j in self._j]))
        rel = relative_pose_arrays(np.stack([x.rotation().matrix() for x in trunks]), p_b,
                                   np.stack([x.rotation().matrix() for x in hands]), p_t, jacobians)
        out = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, B, p, jacobians=jacobians)
        N, n = len(self._k), 3 * L
        cache = dict(p_b=p_b, p_t=p_t)
        if not jacobians:
            cache["y"] = out.reshape(N, n)
            self._cache = cache
            return
        y_hat, jac = out
        J_p, J_bt = jac.p_tb.reshape(N, n, 3), jac.theta_bt.reshape(N, n, 3)
        cache.update(
            y=y_hat.reshape(N, n),
            H_trunk=J_p @ rel.dp_trunk + J_bt @ rel.dbt_trunk + jac.theta_gb.reshape(N, n, 3) @ rel.dgb_trunk,
            H_hand=J_p @ rel.dp_hand + J_bt @ rel.dbt_hand,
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
