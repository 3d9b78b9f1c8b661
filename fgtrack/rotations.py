"""Rotation conventions used everywhere in fgtrack, stated once.

- Quaternions are Hamilton, scalar first: ``q = (w, x, y, z)``.
- ``R_ab`` maps a vector from frame b into frame a: ``v_a = R_ab @ v_b``;
  ``q_ab`` is its quaternion.
- Perturbations are on the right, as in GTSAM: ``R = R_bar @ Exp(dtheta)``,
  so ``dtheta`` is expressed in the frame the rotation maps *from*.

All functions are vectorised over leading dimensions (``...``) and do no
input checking; the I/O layer validates.
"""

from __future__ import annotations

import numpy as np

from fgtrack.models.jit import right_jacobian_into, rodrigues

_EPS = 1e-8


def skew(v: np.ndarray) -> np.ndarray:
    """Skew-symmetric matrix ``[v]x`` with ``[v]x @ u == cross(v, u)``.

    Parameters
    ----------
    v : (..., 3) array

    Returns
    -------
    (..., 3, 3) array
    """
    v = np.asarray(v, dtype=float)
    if v.ndim == 1:
        # Single vector: scalar arithmetic, where numpy's per-call overhead, not
        # arithmetic, would be the cost.
        x, y, z = v.tolist()
        return np.array([0.0, -z, y, z, 0.0, -x, -y, x, 0.0]).reshape(3, 3)
    out = np.zeros(v.shape[:-1] + (3, 3))
    out[..., 0, 1] = -v[..., 2]
    out[..., 0, 2] = v[..., 1]
    out[..., 1, 0] = v[..., 2]
    out[..., 1, 2] = -v[..., 0]
    out[..., 2, 0] = -v[..., 1]
    out[..., 2, 1] = v[..., 0]
    return out


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """Unit quaternion with non-negative scalar part, (..., 4)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0, -q, q)


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of a unit quaternion (w, x, y, z): (..., 4) -> (..., 3, 3)."""
    q = np.asarray(q, dtype=float)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    R = np.empty(q.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1 - 2 * (y * y + z * z)
    R[..., 0, 1] = 2 * (x * y - w * z)
    R[..., 0, 2] = 2 * (x * z + w * y)
    R[..., 1, 0] = 2 * (x * y + w * z)
    R[..., 1, 1] = 1 - 2 * (x * x + z * z)
    R[..., 1, 2] = 2 * (y * z - w * x)
    R[..., 2, 0] = 2 * (x * z - w * y)
    R[..., 2, 1] = 2 * (y * z + w * x)
    R[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return R


def rot_to_quat(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z), w >= 0, of a rotation matrix: (..., 3, 3) -> (..., 4).

    Uses the largest-pivot branch per element, so it is accurate for every angle.
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    R = R.reshape(-1, 3, 3)
    tr = np.trace(R, axis1=1, axis2=2)
    diag = np.stack([R[:, 0, 0], R[:, 1, 1], R[:, 2, 2]], axis=1)
    choice = np.argmax(np.column_stack([tr, diag]), axis=1)
    q = np.empty((R.shape[0], 4))
    for c in range(4):
        idx = choice == c
        if not np.any(idx):
            continue
        M = R[idx]
        if c == 0:
            s = 2.0 * np.sqrt(1.0 + tr[idx])
            q[idx, 0] = 0.25 * s
            q[idx, 1] = (M[:, 2, 1] - M[:, 1, 2]) / s
            q[idx, 2] = (M[:, 0, 2] - M[:, 2, 0]) / s
            q[idx, 3] = (M[:, 1, 0] - M[:, 0, 1]) / s
        else:
            i = c - 1
            j, k = (i + 1) % 3, (i + 2) % 3
            s = 2.0 * np.sqrt(1.0 + M[:, i, i] - M[:, j, j] - M[:, k, k])
            q[idx, 0] = (M[:, k, j] - M[:, j, k]) / s
            q[idx, 1 + i] = 0.25 * s
            q[idx, 1 + j] = (M[:, j, i] + M[:, i, j]) / s
            q[idx, 1 + k] = (M[:, k, i] + M[:, i, k]) / s
    return quat_normalize(q).reshape(shape + (4,))


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of (..., 4) quaternions."""
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (inverse of a unit quaternion), (..., 4)."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1
    return q


def exp_so3(phi: np.ndarray) -> np.ndarray:
    """Rodrigues' formula ``Exp(phi)``: (..., 3) rotation vector [rad] -> (..., 3, 3)."""
    phi = np.asarray(phi, dtype=float)
    if phi.ndim == 1:
        return _exp_so3_single(phi)
    th2 = np.sum(phi * phi, axis=-1)[..., None, None]
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1 - th2 / 6 + th2 * th2 / 120, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24 + th2 * th2 / 720, (1 - np.cos(ths)) / ths**2)
    K = skew(phi)
    return np.eye(3) + a * K + b * (K @ K)


def _exp_so3_single(phi: np.ndarray) -> np.ndarray:
    """:func:`exp_so3` of one (3,) vector in scalar arithmetic (4 us instead of 20 us per call)."""
    return exp_so3_floats(*phi.tolist())


def exp_so3_floats(x: float, y: float, z: float) -> np.ndarray:
    """:func:`exp_so3` of one rotation vector given as three floats [rad], -> (3, 3).

    Scalar arithmetic: for per-sample loops, where numpy's call overhead dominates.
    """
    return np.array(exp_so3_list(x, y, z)).reshape(3, 3)


def exp_so3_list(x: float, y: float, z: float) -> list:
    """:func:`exp_so3_floats` as a row-major list of nine floats (no numpy call at all).

    For loops that go on computing with the entries as Python floats; the
    formula is :func:`fgtrack.models.jit.rodrigues` (run as plain Python).
    """
    return list(rodrigues.py_func(x, y, z))


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vector ``Log(R)`` [rad], (..., 3, 3) -> (..., 3); robust near 0 and pi."""
    q = rot_to_quat(R)
    return quat_to_rotvec(q)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    """Rotation vector [rad] of a unit quaternion, (..., 4) -> (..., 3), angle in [0, pi]."""
    q = quat_normalize(q)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1)
    ang = 2.0 * np.arctan2(s, q[..., 0])
    small = s < _EPS
    scale = np.where(small, 2.0 / np.maximum(q[..., 0], _EPS), ang / np.where(small, 1.0, s))
    return v * scale[..., None]


def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """Unit quaternion of a rotation vector [rad], (..., 3) -> (..., 4)."""
    phi = np.asarray(phi, dtype=float)
    th = np.linalg.norm(phi, axis=-1)
    half = 0.5 * th
    small = th < 1e-6
    k = np.where(small, 0.5 - th**2 / 48, np.sin(half) / np.where(small, 1.0, th))
    return np.concatenate([np.cos(half)[..., None], phi * k[..., None]], axis=-1)


def right_jacobian(phi: np.ndarray) -> np.ndarray:
    """Right Jacobian of SO(3), ``Exp(phi + d) ~ Exp(phi) Exp(Jr(phi) d)``: (..., 3) -> (..., 3, 3).

    :func:`fgtrack.models.jit.right_jacobian_into` over the leading axes.
    """
    phi = np.asarray(phi, dtype=float)
    flat = phi.reshape(-1, 3)
    out = np.empty((flat.shape[0], 3, 3))
    for i, (x, y, z) in enumerate(flat.tolist()):
        right_jacobian_into.py_func(x, y, z, out[i])
    return out.reshape(phi.shape[:-1] + (3, 3))


def rotation_angle(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Smallest rotation angle [rad] between two rotations, (..., 3, 3) -> (...).

    Computed from the quaternion of ``R_a^T R_b`` so that it is accurate for
    small angles (the trace formula loses half the digits there).
    """
    dq = rot_to_quat(np.swapaxes(R_a, -1, -2) @ R_b)
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., 1:], axis=-1), np.abs(dq[..., 0]))


def quat_angle(q_a: np.ndarray, q_b: np.ndarray) -> np.ndarray:
    """Smallest rotation angle [rad] between two unit quaternions, (..., 4) -> (...)."""
    dq = quat_mul(quat_conj(q_a), q_b)
    return 2.0 * np.arctan2(np.linalg.norm(dq[..., 1:], axis=-1), np.abs(dq[..., 0]))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation matrix nearest to ``M`` (3, 3) in the Frobenius norm (SVD, determinant forced to +1).

    With ``M = sum_k b_k a_k^T`` it is the R minimising ``sum_k |b_k - R a_k|^2`` (Wahba's problem, Kabsch).
    """
    U, _, Vt = np.linalg.svd(M)
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))]) @ Vt
