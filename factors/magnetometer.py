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
One 3L-dimensional factor costs less than L three-dimensional ones (one call, not L).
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
    return row_noise(row_sigma(sigma, axes), huber_k)


def row_sigma(sigma: np.ndarray, axes: np.ndarray | None = None) -> np.ndarray:
    """(3L,) sigma of each row of a factor: per-magnetometer ``sigma`` (L,), unused ``axes`` scaled out."""
    s = np.repeat(np.asarray(sigma, dtype=float), 3)
    if axes is not None:
        s = np.where(np.asarray(axes, dtype=bool).reshape(-1), s, s * UNUSED_AXIS_SCALE)
    return s


def row_noise(s: np.ndarray, huber_k: float | None):
    """Diagonal noise of row sigmas ``s``, Huber-robust (``Scalar`` reweighting) if ``huber_k``."""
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

    A Python factor spends most of each call in numpy's per-call overhead. For
    the optimiser, :meth:`linearize` and :meth:`error` evaluate all factors at
    once, in one call of :func:`magnetometer_model` and its Jacobians: the
    whitened, Huber-reweighted rows of the factors that share a keyframe and an
    earth-field knot are handed to gtsam as one Jacobian factor (the same
    quadratic form as gtsam's own linearisation of those factors, tested), and
    the robust cost is summed in numpy.

    For optimisers that call factors one by one (ISAM2), :meth:`factor` and
    :meth:`factors` give gtsam factors: each looks its rows up in the cache of
    :meth:`prepare` (when called with the Values about to be linearised) and
    otherwise computes its own value exactly as :func:`magnetometer_factor`
    does: same model, same chain rule, so both paths agree (tested).

    Parameters
    ----------
    params : MagneticParams
        Parameters of all L magnetometers (those not estimated stay at these values).
    layout : CalibrationLayout
    huber_k : float, optional
        The Huber threshold (in sigmas) of the factors' noise models, None when
        they are not robust (:func:`magnetometer_noise`).
    """

    def __init__(self, params: MagneticParams, layout: CalibrationLayout, huber_k: float | None = None):
        self.params = copy.deepcopy(params)
        self.layout = layout
        self.huber_k = None if not huber_k else float(huber_k)
        self._sigma = []    # (3 Lv,) sigma of each factor's rows
        self._rows = None   # stacked readings, sigmas and validity in the full (N, 3L) layout
        self._groups = None # carriers of the stacked linearisation
        self._state_keys = None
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
        robust = isinstance(noise, gtsam.noiseModel.Robust)
        if robust != (self.huber_k is not None):
            raise ValueError("magnetometer batch: the noise model must be robust exactly when huber_k is set")
        self.record(k, j, y, mags, (noise.noise() if robust else noise).sigmas(), pred)
        return self.factor(len(self._k) - 1, noise)

    def record(self, k: int, j: int, y: np.ndarray, mags, sigma, pred: SamplePrediction | None = None) -> None:
        """Sample ``k``'s readings, for :meth:`linearize` and :meth:`error` only (no gtsam factor is built).

        ``sigma`` (3 Lv,): the 1-sigma of each row (:func:`row_sigma`); the
        noise is Huber-robust when the batch has ``huber_k``.
        """
        self._k.append(k)
        self._j.append(j)
        self._i.append(k if pred is None else int(pred.keyframe))
        self._pred.append(pred)
        self._mags.append(np.array([int(l) for l in mags]))
        self._y.append(np.asarray(y, dtype=float).reshape(-1, 3))
        self._sigma.append(np.asarray(sigma, dtype=float).reshape(-1))
        self._rows = self._groups = self._state_keys = None

    def noise(self, i: int):
        """The noise model of factor ``i`` (diagonal, Huber-robust when the batch has ``huber_k``)."""
        return row_noise(self._sigma[i], self.huber_k)

    def factors(self) -> gtsam.NonlinearFactorGraph:
        """gtsam factors of every recorded sample (for optimisers that linearise factor by factor, e.g. ISAM2)."""
        graph = gtsam.NonlinearFactorGraph()
        for i in range(len(self._k)):
            graph.add(self.factor(i))
        return graph

    def factor(self, i: int, noise=None) -> gtsam.CustomFactor:
        """The gtsam factor of recorded sample ``i``: served from :meth:`prepare`'s cache, else computed on its own."""
        k, j, kf, pred, mags, y = self._k[i], self._j[i], self._i[i], self._pred[i], self._mags[i], self._y[i]
        noise = self.noise(i) if noise is None else noise
        # The factor's own evaluation, only built when a callback finds no prepared cache (e.g. in ISAM2).
        direct = None

        def own(values, H):
            nonlocal direct
            if direct is None:
                direct = _direct_error(k, j, y, mags, self.params, self.layout, pred)
            return direct(values, H)
        y_flat = y.reshape(-1)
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
                return own(values, H)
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

    def _read_states(self, values: gtsam.Values):
        """Each factor's keyframe states and earth field at ``values``, read in bulk.

        A keyframe's own factor does not involve its velocities (dt = 0): zeros stand in.
        """
        if self._state_keys is None or self._state_keys[0].size != len(self._k):
            i, j = np.array(self._i), np.array(self._j)
            pred = np.array([pr is not None for pr in self._pred], dtype=bool)
            key = lambda f, idx: np.array([f(int(a)) for a in idx], dtype=np.uint64)  # noqa: E731
            self._state_keys = (key(keys.trunk_pose, i), key(keys.hand_pose, i), key(keys.trunk_vel, i[pred]),
                                key(keys.hand_vel, i[pred]), key(keys.earth_field, j), pred)
        kx, kh, kv, ku, ke, pred = self._state_keys
        N = kx.size
        R, p = keys.read_poses(values, np.concatenate([kx, kh]))
        B = earth_field_3d(keys.read_vectors(values, "e", ke))
        v_b, v_t = np.zeros((N, 3)), np.zeros((N, 3))
        if pred.any():
            v_b[pred], v_t[pred] = keys.read_vectors(values, "v", kv), keys.read_vectors(values, "u", ku)
        return R[:N], p[:N], R[N:], p[N:], v_b, v_t, B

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
        R_gb, p_b, R_gt, p_t, v_b, v_t, B = self._read_states(values)
        cache = dict(p_b=p_b, p_t=p_t, v_t=v_t)
        any_pred = any(pr is not None for pr in self._pred)
        if any_pred:
            dt, d_b, d_t, g = self._deltas()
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

    # ------------------------------------------------------------------ stacked linearisation

    def _stacked_rows(self):
        """Readings, row sigmas and validity of all factors in the full (N, 3L) row layout."""
        if self._rows is None:
            N, L = len(self._k), self.params.n_mag
            y, sigma, valid = np.zeros((N, 3 * L)), np.ones((N, 3 * L)), np.zeros((N, 3 * L), dtype=bool)
            for a, (mags, ya, sa) in enumerate(zip(self._mags, self._y, self._sigma)):
                rows = (3 * mags[:, None] + np.arange(3)).reshape(-1)
                y[a, rows], sigma[a, rows], valid[a, rows] = ya.reshape(-1), sa, True
            self._rows = (y, sigma, valid)
        return self._rows

    def _whitened(self):
        """Whitened residuals r (N, 3L), robust square-root weights and the robust cost of each row, from the cache.

        As gtsam's ``Robust`` noise with ``Scalar`` reweighting: each component
        ``r = (h - y) / sigma`` weighs ``sqrt(w(r))`` with Huber's
        ``w = min(1, k / |r|)`` and costs ``r^2 / 2`` or ``k |r| - k^2 / 2``.
        Rows of magnetometers without a valid reading have weight and cost 0.
        """
        y, sigma, valid = self._stacked_rows()
        r = np.where(valid, (self._cache["y"] - y) / sigma, 0.0)
        a = np.abs(r)
        k = self.huber_k
        if k is None:
            return r, valid.astype(float), 0.5 * r * r
        outside = a > k
        sqrt_w = np.where(outside, np.sqrt(k / np.where(outside, a, 1.0)), 1.0) * valid
        cost = np.where(outside, k * a - 0.5 * k * k, 0.5 * r * r)
        return r, sqrt_w, cost

    def error(self, values: gtsam.Values) -> float:
        """Sum of the factors' ``error`` (robust cost) at ``values``, evaluated in one model call."""
        if not self._k:
            return 0.0
        self.prepare(values, False)
        try:
            return float(np.sum(self._whitened()[2]))
        finally:
            self.clear()

    def _columns(self) -> list[tuple[str, int]]:
        """Column blocks of the stacked rows: (name, dimension), in the carriers' key order."""
        L, lay = self.params.n_mag, self.layout
        cols = [("x", 6), ("h", 6), ("v", 3), ("u", 3), ("e", 2)]
        cols += [("s", 1)] * lay.scale + [("m", 3)] * lay.magnet
        cols += [(f"p{l}", 3) for l in range(L)] * lay.positions + [(f"a{l}", 9) for l in range(L)] * lay.maps
        return cols

    def _carriers(self):
        """One stand-in factor per (keyframe, earth-field knot) serving the stacked whitened rows of its factors.

        Its keys are the keyframe's trunk pose, hand pose and both velocities,
        the knot, and every calibration variable of the layout; a factor not
        using a key has zeros there (a keyframe's own sample has no velocity
        term), and unused rows are zero, which adds nothing to the quadratic form.
        """
        if self._groups is not None:
            return self._groups
        N, n = len(self._k), 3 * self.params.n_mag
        i, j = np.array(self._i), np.array(self._j)
        group_keys, gi = np.unique(i * (j.max() + 1) + j, return_inverse=True)
        gi = gi.reshape(-1)
        order = np.argsort(gi, kind="stable")
        first = np.searchsorted(gi[order], np.arange(group_keys.size))
        slot = np.empty(N, dtype=int)
        slot[order] = np.arange(N) - first[gi[order]]
        G, M = group_keys.size, int(slot.max()) + 1
        cols = self._columns()
        edges = np.cumsum([0] + [d for _, d in cols])
        # Each key's block of each carrier stored column-major: gtsam copies it into its Jacobian
        # about twice as fast as a strided view of a row-major array.
        At = np.zeros((G, edges[-1], M * n))  # carrier g's Jacobian transposed: At[g, a:b].T is key b's block
        E = np.zeros((G, M * n))
        lay, L = self.layout, self.params.n_mag
        cal = ([keys.MOMENT_SCALE] * lay.scale + [keys.MAGNET_OFFSET] * lay.magnet
               + [keys.mag_position(l) for l in range(L)] * lay.positions
               + [keys.mag_calibration(l) for l in range(L)] * lay.maps)
        graph = gtsam.NonlinearFactorGraph()
        noise = gtsam.noiseModel.Unit.Create(M * n)
        members = order[first]  # one factor of each group
        carrier_keys = np.zeros((G, len(cols)), dtype=np.uint64)
        for g in range(G):
            kf, knot = int(i[members[g]]), int(j[members[g]])
            fkeys = [keys.trunk_pose(kf), keys.hand_pose(kf), keys.trunk_vel(kf), keys.hand_vel(kf),
                     keys.earth_field(knot)] + cal
            carrier_keys[g] = fkeys

            def serve(this, values, H, A=[At[g, a:b].T for a, b in zip(edges[:-1], edges[1:])], e=E[g]):
                if H is not None:
                    for b, block in enumerate(A):
                        H[b] = block
                return e

            graph.add(gtsam.CustomFactor(noise, fkeys, serve))
        self._groups = dict(graph=graph, At=At, E=E, keys=carrier_keys, diagonal=None, group=gi, slot=slot, edges=edges, rows=M * n)
        return self._groups

    def diagonal(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """diag(J^T J) of the last :meth:`linearize`: (keys (G,), squares (G, d)) per key block, keys repeating."""
        c = self._carriers()
        if c["diagonal"] is None:
            return []
        edges = c["edges"]
        return [(c["keys"][:, b], c["diagonal"][:, edges[b]:edges[b + 1]]) for b in range(len(edges) - 1)]

    def linearize(self, values: gtsam.Values) -> gtsam.GaussianFactorGraph:
        """All factors linearised at ``values`` in one model call: one JacobianFactor per (keyframe, knot).

        The stacked factors' quadratic form (whitened, Huber-reweighted rows)
        equals the sum of the single factors' as gtsam linearises them.
        """
        if not self._k:
            return gtsam.GaussianFactorGraph()
        c = self._carriers()
        self.prepare(values, True)
        try:
            cache = self._cache
            r, sqrt_w, _ = self._whitened()
            y, sigma, _ = self._stacked_rows()
            N, n = r.shape
            lay, L = self.layout, self.params.n_mag
            edges = c["edges"]
            F = np.zeros((N, n, edges[-1]))
            F[..., 0:6], F[..., 6:12] = cache["H_trunk"], cache["H_hand"]
            if "H_vb" in cache:
                F[..., 12:15], F[..., 15:18] = cache["H_vb"], cache["H_vt"]
            F[..., 18:20] = cache["H_B"]
            col = 20
            if lay.scale:
                F[..., col:col + 1] = cache["J_s"]
                col += 1
            if lay.magnet:
                F[..., col:col + 3] = cache["J_m"]
                col += 3
            for on, J, d in ((lay.positions, cache["J_pos"], 3), (lay.maps, cache["J_cal"], 9)):
                if not on:
                    continue
                for l in range(L):  # y_l depends on magnetometer l's own parameters only
                    F[:, 3 * l:3 * l + 3, col + d * l:col + d * (l + 1)] = J[:, l]
                col += d * L
            F *= (sqrt_w / sigma)[..., None]
            G, M = c["E"].shape[0], c["rows"] // n
            c["At"].reshape(G, edges[-1], M, n)[c["group"], :, c["slot"], :] = np.swapaxes(F, 1, 2)
            c["E"].reshape(G, M, n)[c["group"], c["slot"]] = sqrt_w * r
            c["diagonal"] = np.einsum("gdr,gdr->gd", c["At"], c["At"])
        finally:
            self.clear()
        return c["graph"].linearize(values)
