"""Magnetometer model: earth field plus the magnet's dipole field (paper eq. 7-15).

Magnetometer ``l`` on the base reads, in its own frame,

    y_l = A_l R_bl^T ( R_gb^T B_g + k J(r_l) m_b )
    r_l = p_tb + R_bt p_tm - p_bl                      (magnet relative to magnetometer, frame b)
    m_b = s R_bt R_tm m_m                              (moment in frame b)
    J(r) = (3 r r^T - |r|^2 I) / |r|^5

with ``k`` the field scale (:attr:`fgtrack.types.Setup.field_scale`: mu0/4pi in the
unit of /mag), ``s`` a moment scale (1 nominal), ``A_l`` a residual linear
calibration map (identity nominal: scale and misalignment left over after the
magnetometer calibration). Orientation perturbations are on the right:
``R_bt <- R_bt Exp(dtheta_bt)``, ``R_gb <- R_gb Exp(dtheta_gb)``.

The numpy functions are vectorised over leading sample dimensions ``...``;
:func:`magnetometer_kernel` is the compiled single-sample form with the
Jacobians the EKF uses (:mod:`fgtrack.models.jit`). None does input checking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.models.jit import mat3_mul, mat3_tvec, mat3_vec, njit
from fgtrack.models.segment import earth_field_reading as earth_field_reading_one
from fgtrack.rotations import quat_to_rot


@dataclass
class MagneticParams:
    """Parameters of the magnetometer model (setup values, possibly being estimated).

    Attributes
    ----------
    mag_position : (L, 3) array, m
        p^b_l.
    mag_rotation : (L, 3, 3) array
        R_bl.
    magnet_position : (3,) array, m
        p^t_m.
    magnet_rotation : (3, 3) array
        R_tm.
    magnet_moment : (3,) array, A m^2
        m_m, in the magnet frame.
    field_scale : float
        k: mu0/4pi in the unit of /mag per (A m^2 / m^3).
    moment_scale : float
        s, multiplies the moment (1 nominal).
    calibration : (L, 3, 3) array
        A_l, residual calibration maps (identity nominal).
    """

    mag_position: np.ndarray
    mag_rotation: np.ndarray
    magnet_position: np.ndarray
    magnet_rotation: np.ndarray
    magnet_moment: np.ndarray
    field_scale: float
    moment_scale: float = 1.0
    calibration: np.ndarray | None = None

    def __post_init__(self):
        self.mag_position = np.asarray(self.mag_position, dtype=float).reshape(-1, 3)
        L = self.mag_position.shape[0]
        self.mag_rotation = np.asarray(self.mag_rotation, dtype=float).reshape(L, 3, 3)
        if self.calibration is None:
            self.calibration = np.tile(np.eye(3), (L, 1, 1))
        self.calibration = np.asarray(self.calibration, dtype=float).reshape(L, 3, 3)

    @property
    def n_mag(self) -> int:
        return self.mag_position.shape[0]

    @classmethod
    def from_setup(cls, setup) -> "MagneticParams":
        """Nominal parameters from a :class:`fgtrack.types.Setup`."""
        return cls(
            mag_position=setup.mag_position,
            mag_rotation=quat_to_rot(setup.mag_orientation),
            magnet_position=setup.magnet_position,
            magnet_rotation=quat_to_rot(setup.magnet_orientation),
            magnet_moment=setup.magnet_moment,
            field_scale=setup.field_scale,
        )

    def subset(self, mags) -> "MagneticParams":
        mags = list(mags)
        return MagneticParams(
            self.mag_position[mags], self.mag_rotation[mags], self.magnet_position,
            self.magnet_rotation, self.magnet_moment, self.field_scale,
            self.moment_scale, self.calibration[mags],
        )


def dipole_field(r: np.ndarray, m: np.ndarray, scale: float = 1.0) -> np.ndarray:
    """Dipole field ``scale * J(r) m`` at offset ``r`` from a dipole of moment ``m``,
    ``J(r) = (3 r r^T - |r|^2 I) / |r|^5`` (paper eq. 8), for any number of points and moments
    (the simulator's point-dipole field; the estimators read it through :func:`magnetometer_kernel`).

    Parameters
    ----------
    r : (..., 3) array, m
    m : (..., 3) array, A m^2
    scale : float
        1e-7 gives tesla (mu0/4pi); 0.1 gives microtesla.

    Returns
    -------
    (..., 3) array
    """
    r = np.asarray(r, dtype=float)
    m = np.asarray(m, dtype=float)
    rho2 = np.sum(r * r, axis=-1, keepdims=True)
    rm = np.sum(r * m, axis=-1, keepdims=True)
    return scale * (3.0 * r * rm - rho2 * m) / rho2**2.5


@dataclass
class MagneticJacobians:
    """Jacobians of :func:`magnetometer_model`, one block per magnetometer.

    Shapes are ``(..., L, 3, n)`` with ``n`` the dimension of the variable;
    units are those of /mag per unit of the variable (m, rad, 1, A m^2).

    Attributes
    ----------
    p_tb : (..., L, 3, 3)
    theta_bt : (..., L, 3, 3)
        Right perturbation of R_bt.
    theta_gb : (..., L, 3, 3)
        Right perturbation of R_gb.
    earth_field : (..., L, 3, 3)
        w.r.t. B_g.
    moment_scale : (..., L, 3, 1)
    magnet_moment : (..., L, 3, 3)
        w.r.t. m_m (in the magnet frame), at the current moment scale.
    magnet_position : (..., L, 3, 3)
        w.r.t. p^t_m.
    mag_position : (..., L, 3, 3)
        w.r.t. p^b_l of the same magnetometer l (the others do not enter y_l).
    calibration : (..., L, 3, 9)
        w.r.t. the row-major entries of A_l.
    """

    p_tb: np.ndarray
    theta_bt: np.ndarray
    theta_gb: np.ndarray
    earth_field: np.ndarray
    moment_scale: np.ndarray
    magnet_moment: np.ndarray
    magnet_position: np.ndarray
    mag_position: np.ndarray
    calibration: np.ndarray


def magnetometer_model(p_tb, R_bt, R_gb, B_g, params: MagneticParams, jacobians: bool = False):
    """Predicted readings of all L magnetometers (paper eq. 7-15, with R_bl and A_l).

    The vectorised form of :func:`magnetometer_kernel` (the one implementation of
    the model): the kernel run over the leading axes, which broadcast.

    Parameters
    ----------
    p_tb : (..., 3) array, m
        Target (hand IMU) position in the base frame.
    R_bt : (..., 3, 3) array
        Relative orientation, target to base.
    R_gb : (..., 3, 3) array
        Global trunk orientation.
    B_g : (..., 3) array, unit of /mag
        Earth field in the global frame.
    params : MagneticParams
    jacobians : bool
        Also return :class:`MagneticJacobians`.

    Returns
    -------
    y : (..., L, 3) array, unit of /mag
        Readings in each magnetometer's frame.
    jac : MagneticJacobians
        Only when ``jacobians`` is true.
    """
    p_tb, R_bt, R_gb, B_g = (np.asarray(v, dtype=float) for v in (p_tb, R_bt, R_gb, B_g))
    lead = np.broadcast_shapes(p_tb.shape[:-1], R_bt.shape[:-2], R_gb.shape[:-2], B_g.shape[:-1])
    flat = lambda v, tail: np.ascontiguousarray(np.broadcast_to(v, lead + tail).reshape((-1,) + tail))  # noqa: E731
    p, Rbt, Rgb, B = flat(p_tb, (3,)), flat(R_bt, (3, 3)), flat(R_gb, (3, 3)), flat(B_g, (3,))
    n, L = p.shape[0], params.n_mag
    out = [np.empty((n, L, 3)) for _ in range(2)] + [np.empty((n, L, 3, 3)) for _ in range(4)] \
        + [np.empty((n, L, 3)) for _ in range(2)] + [np.empty((n, L, 3, 3))]
    m_t = np.ascontiguousarray(params.magnet_rotation @ params.magnet_moment)
    _magnetometer_batch(p, Rbt, Rgb, B, np.ascontiguousarray(params.mag_position, dtype=float),
                        np.ascontiguousarray(params.mag_rotation, dtype=float),
                        np.ascontiguousarray(params.calibration, dtype=float), m_t,
                        np.ascontiguousarray(params.magnet_position, dtype=float), float(params.field_scale),
                        float(params.moment_scale), *out)
    y, _, d_p, d_bt, d_gb, d_B, d_s, zl, d_mb = (o.reshape(lead + o.shape[1:]) for o in out)
    if not jacobians:
        return y
    R_btL = np.broadcast_to(R_bt, lead + (3, 3))[..., None, :, :]
    d_A = np.zeros(y.shape + (9,))
    for i in range(3):
        d_A[..., i, 3 * i:3 * i + 3] = zl
    return y, MagneticJacobians(
        p_tb=d_p, theta_bt=d_bt, theta_gb=d_gb, earth_field=d_B, moment_scale=d_s[..., None],
        magnet_moment=params.moment_scale * (d_mb @ R_btL @ params.magnet_rotation),
        magnet_position=d_p @ R_btL, mag_position=-d_p, calibration=d_A,
    )


@njit
def geometry_jacobians(d_p, R_bt, d_pm):
    """Jacobians of :func:`magnetometer_kernel`'s readings w.r.t. the geometry, from its ``d_p``.

    Parameters
    ----------
    d_p : (L, 3, 3) array, unit of /mag per m
        ``d y_l / d p_tb``. With a minus sign it is also ``d y_l / d p^b_l``
        (magnetometer l's own position; the others do not enter ``y_l``).
    R_bt : (3, 3) array
    d_pm : (L, 3, 3) array, unit of /mag per m (filled)
        ``d y_l / d p^t_m = d_p[l] R_bt`` (the magnet's offset in frame t).
    """
    for l in range(d_p.shape[0]):
        mat3_mul(d_p[l], R_bt, d_pm[l])


@njit
def magnetometer_kernel(p_tb, R_bt, R_gb, B_g, mag_position, mag_rotation, calibration, m_t, magnet_position,
                        field_scale, moment_scale, y, earth, d_p, d_bt, d_gb, d_B, d_s, zl, d_mb):
    """:func:`magnetometer_model` for one sample, compiled, with the Jacobians a filter needs.

    Parameters
    ----------
    p_tb : (3,) array, m
    R_bt, R_gb : (3, 3) arrays
    B_g : (3,) array, unit of /mag
    mag_position : (L, 3) array, m
        p^b_l.
    mag_rotation : (L, 3, 3) array
        R_bl.
    calibration : (L, 3, 3) array
        A_l.
    m_t : (3,) array, A m^2
        The moment in frame t, ``R_tm m_m``.
    magnet_position : (3,) array, m
        p^t_m.
    field_scale, moment_scale : float
        k and s.

    Outputs (filled in place)
    -------------------------
    y : (L, 3) array
        The readings, unit of /mag.
    earth : (L, 3) array
        Their earth-field part ``A_l R_bl^T R_gb^T B_g``.
    d_p, d_bt, d_gb, d_B : (L, 3, 3) arrays
        Jacobians w.r.t. p_tb [/m], the right perturbations of R_bt and R_gb [/rad], B_g [1].
    d_s : (L, 3) array
        w.r.t. the moment scale: the magnet's part per unit scale (``y = earth + s d_s``).
    zl : (L, 3) array
        ``R_bl^T z_l`` (z_l the field in frame b): d y_li / d A_l[i, j] = zl_j.
    d_mb : (L, 3, 3) array
        w.r.t. the magnet's moment in frame b, ``s R_bt m_t``: ``A_l R_bl^T k J(r_l)``.

    The readings depend on the magnetometers' positions and the magnet's
    offset only through ``r_l = p_tb + R_bt p^t_m - p^b_l``, so ``d_p`` gives
    their Jacobians too (:func:`geometry_jacobians`).
    """
    L = mag_position.shape[0]
    k, s = field_scale, moment_scale
    pm = np.empty(3)
    m_bt = np.empty(3)
    B_b = np.empty(3)
    mat3_vec(R_bt, magnet_position, pm)                # R_bt p_tm
    mat3_vec(R_bt, m_t, m_bt)                          # moment in b per unit scale
    mat3_tvec(R_gb, B_g, B_b)                          # R_gb^T B_g
    J, G, T, M, MT = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3)), np.empty((3, 3))
    r, Jm, z = np.empty(3), np.empty(3), np.empty(3)
    for l in range(L):
        for i in range(3):
            r[i] = p_tb[i] + pm[i] - mag_position[l, i]
        rho2 = r[0] * r[0] + r[1] * r[1] + r[2] * r[2]
        inv5 = k * rho2 ** -2.5
        rm = s * (r[0] * m_bt[0] + r[1] * m_bt[1] + r[2] * m_bt[2])
        c = 5.0 * rm / rho2
        for i in range(3):
            for j in range(3):
                J[i, j] = inv5 * (3.0 * r[i] * r[j])                       # k J(r), eq. 8
                G[i, j] = 3.0 * inv5 * (s * (r[i] * m_bt[j] + m_bt[i] * r[j]) - c * r[i] * r[j])
            J[i, i] -= inv5 * rho2
            G[i, i] += 3.0 * inv5 * rm                                       # d/dr [k J(r) m_b]
        mat3_vec(J, m_bt, Jm)
        for i in range(3):
            z[i] = B_b[i] + s * Jm[i]
        # M = A_l R_bl^T
        for i in range(3):
            for j in range(3):
                M[i, j] = (calibration[l, i, 0] * mag_rotation[l, j, 0] + calibration[l, i, 1] * mag_rotation[l, j, 1]
                           + calibration[l, i, 2] * mag_rotation[l, j, 2])
        mat3_vec(M, z, y[l])
        mat3_vec(M, B_b, earth[l])
        mat3_vec(M, Jm, d_s[l])
        mat3_tvec(mag_rotation[l], z, zl[l])
        mat3_mul(M, G, d_p[l])
        mat3_mul(M, J, d_mb[l])
        # d y / d θ_bt = -M (G [R_bt p_tm]x + J [m_b]x) R_bt  (skew(R a) R = R skew(a))
        for i in range(3):
            T[i, 0] = G[i, 1] * pm[2] - G[i, 2] * pm[1] + s * (J[i, 1] * m_bt[2] - J[i, 2] * m_bt[1])
            T[i, 1] = G[i, 2] * pm[0] - G[i, 0] * pm[2] + s * (J[i, 2] * m_bt[0] - J[i, 0] * m_bt[2])
            T[i, 2] = G[i, 0] * pm[1] - G[i, 1] * pm[0] + s * (J[i, 0] * m_bt[1] - J[i, 1] * m_bt[0])
        mat3_mul(M, T, MT)
        mat3_mul(MT, R_bt, d_bt[l])
        for i in range(3):
            for j in range(3):
                d_bt[l, i, j] = -d_bt[l, i, j]
            # d y / d θ_gb = M [B_b]x, d y / d B_g = M R_gb^T
            d_gb[l, i, 0] = M[i, 1] * B_b[2] - M[i, 2] * B_b[1]
            d_gb[l, i, 1] = M[i, 2] * B_b[0] - M[i, 0] * B_b[2]
            d_gb[l, i, 2] = M[i, 0] * B_b[1] - M[i, 1] * B_b[0]
        for i in range(3):
            for j in range(3):
                d_B[l, i, j] = M[i, 0] * R_gb[j, 0] + M[i, 1] * R_gb[j, 1] + M[i, 2] * R_gb[j, 2]


@njit
def _magnetometer_batch(p_tb, R_bt, R_gb, B_g, mag_position, mag_rotation, calibration, m_t, magnet_position,
                        field_scale, moment_scale, y, earth, d_p, d_bt, d_gb, d_B, d_s, zl, d_mb):
    """:func:`magnetometer_kernel` over the first axis of its state and output arrays."""
    for k in range(p_tb.shape[0]):
        magnetometer_kernel(p_tb[k], R_bt[k], R_gb[k], B_g[k], mag_position, mag_rotation, calibration, m_t,
                            magnet_position, field_scale, moment_scale, y[k], earth[k], d_p[k], d_bt[k], d_gb[k],
                            d_B[k], d_s[k], zl[k], d_mb[k])


def magnet_offsets(p_tb, R_bt, params: MagneticParams) -> np.ndarray:
    """Offsets r_l from each magnetometer to the magnet centre, frame b.

    Parameters
    ----------
    p_tb : (..., 3) array, m
    R_bt : (..., 3, 3) array
    params : MagneticParams

    Returns
    -------
    (..., L, 3) array, m
    """
    p_mb = np.asarray(p_tb) + np.asarray(R_bt) @ params.magnet_position
    return p_mb[..., None, :] - params.mag_position


def snr_db(mag_normalized: np.ndarray) -> np.ndarray:
    """The paper's SNR (eq. 23), ``20 log10 ||y_l||`` of normalized readings.

    Parameters
    ----------
    mag_normalized : (..., 3) array
        Readings in units of the undisturbed earth-field norm.

    Returns
    -------
    (...) array, dB (NaN where the reading is missing)
    """
    return 20.0 * np.log10(np.linalg.norm(mag_normalized, axis=-1))


def earth_field_reading(R_gb, B_g, params: MagneticParams) -> np.ndarray:
    """The earth-field part of every magnetometer's reading, ``A_l R_bl^T R_gb^T B_g``.

    The magnet's part is ``magnetometer_model(...) - earth_field_reading(...)``. The reading of
    one magnetometer is :func:`fgtrack.models.segment.earth_field_reading` (the one implementation).

    Parameters
    ----------
    R_gb : (..., 3, 3) array
    B_g : (..., 3) array, unit of /mag
    params : MagneticParams

    Returns
    -------
    (..., L, 3) array, unit of /mag
    """
    R_gb, B_g = np.asarray(R_gb, dtype=float), np.asarray(B_g, dtype=float)
    lead = np.broadcast_shapes(R_gb.shape[:-2], B_g.shape[:-1])
    Rgb = np.ascontiguousarray(np.broadcast_to(R_gb, lead + (3, 3)).reshape(-1, 3, 3))
    B = np.ascontiguousarray(np.broadcast_to(B_g, lead + (3,)).reshape(-1, 3))
    h = np.empty((Rgb.shape[0], params.n_mag, 3))
    _earth_field_batch(Rgb, B, np.ascontiguousarray(params.calibration, dtype=float),
                       np.ascontiguousarray(params.mag_rotation, dtype=float), h)
    return h.reshape(lead + (params.n_mag, 3))


@njit
def _earth_field_batch(R_gb, B_g, calibration, mag_rotation, h):
    """:func:`fgtrack.models.segment.earth_field_reading` (no offset) of every magnetometer and sample."""
    zero = np.zeros(3)
    for k in range(R_gb.shape[0]):
        for l in range(calibration.shape[0]):
            h[k, l] = earth_field_reading_one(R_gb[k], B_g[k], calibration[l], zero, mag_rotation[l])[0]