"""Optical reference from a C3D file of marker clusters on trunk and hand (``fgtrack import c3d``).

The marker map (TOML) names each cluster's markers with their positions in the
cluster's own frame c (e.g. from the holder's drawing) and the IMU's origin in
that frame::

    units = "mm"                       # of the positions below (mm or m)
    max_offset_s = 2.0                 # optional: clock offset searched
    offset_guess_s = 0.0               # optional: optical time 0 on the recording's clock, roughly

    [trunk]
    imu_origin = [0.0, 0.0, -10.0]
    [trunk.markers]
    T1 = [40.0, 0.0, 0.0]
    T2 = [-20.0, 35.0, 0.0]
    T3 = [-20.0, -35.0, 0.0]
    T4 = [0.0, 0.0, 30.0]

    [hand]
    ...

Per frame, each cluster's pose in the optical frame o is the least-squares
rigid fit (Kabsch) of its visible markers (at least three; fewer: a NaN row).
Against the IMUs:

- the clock offset: :func:`fgtrack.evaluation.estimate_time_offset`, the hand
  gyroscope's angular speed against the hand cluster's;
- each cluster-to-IMU rotation R_bc, R_tc: the rotation that best maps the
  cluster's angular velocity (frame c, from consecutive poses) onto the
  gyroscope's (bias removed as the mean), by the same mean-rotation fit as
  :func:`fgtrack.evaluation.average_quaternion` (Wahba's problem);
- the optical frame's heading in frame g, from the base IMU's accelerometer and
  magnetometer at quasi-static samples (their rotation averaged with
  :func:`fgtrack.evaluation.average_quaternion`); where no sample qualifies it
  stays the identity (``fgtrack evaluate`` aligns the global orientation anyway).

The result is the recording's ``/reference`` (time on the recording's clock,
p_tb, q_bt, q_gb).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field

import numpy as np

from fgtrack.errors import InputError
from fgtrack.evaluation import average_quaternion, estimate_time_offset, interpolate_slerp
from fgtrack.rotations import nearest_rotation, quat_conj, quat_mul, quat_to_rot, quat_to_rotvec, rot_to_quat
from fgtrack.toml_config import read_toml
from fgtrack.types import Recording, Reference

LENGTH_UNITS = {"mm": 1e-3, "m": 1.0, "cm": 1e-2}
#: Header of a C3D file: 512 bytes, 16-bit words.
_C3D_HEADER = 512


@dataclass
class Cluster:
    """A rigid marker cluster: marker names, their positions in frame c [m], the IMU origin in frame c [m]."""

    name: str
    markers: list
    positions: np.ndarray
    imu_origin: np.ndarray


@dataclass
class MarkerMap:
    trunk: Cluster
    hand: Cluster
    max_offset: float = 2.0
    offset_guess: float = 0.0


@dataclass
class C3dImport:
    """Result of :func:`import_c3d`: the recording with its reference, and what was estimated."""

    recording: Recording
    time_offset: float
    q_cb: np.ndarray      # cluster frame -> base IMU frame: R_bc as quaternion q_bc
    q_ct: np.ndarray      # q_tc
    q_go: np.ndarray
    report: list = field(default_factory=list)


# --------------------------------------------------------------------------- files


def read_marker_map(path) -> MarkerMap:
    """Read a marker map (see the module docstring).

    Raises
    ------
    InputError
        Naming the file and key of the first problem.
    """
    top = read_toml(path)
    scale = LENGTH_UNITS[top.string("units", default="mm", choices=tuple(LENGTH_UNITS))]
    clusters = {}
    for name in ("trunk", "hand"):
        t = top.table(name)
        m = t.table("markers")
        names = list(m.keys())
        if len(names) < 3:
            raise m.error(None, f"{len(names)} markers, a rigid cluster needs at least 3")
        pos = np.array([m.array(k, (3,)) for k in names]) * scale
        centred = pos - pos.mean(axis=0)
        if np.linalg.svd(centred, compute_uv=False)[1] < 1e-3 * 0.01:  # collinear within 0.01 mm
            raise m.error(None, "markers are collinear: they do not fix a rotation")
        m.finish()
        clusters[name] = Cluster(name, names, pos, t.array("imu_origin", (3,)) * scale)
        t.finish()
    mm = MarkerMap(clusters["trunk"], clusters["hand"],
                   max_offset=top.number("max_offset_s", default=2.0, positive=True),
                   offset_guess=top.number("offset_guess_s", default=0.0))
    top.finish()
    return mm


def check_c3d_header(path: str) -> dict:
    """Check a C3D file's header against its size before any data are read.

    Returns
    -------
    dict with ``points``, ``analog``, ``frames``, ``float`` (bool), ``data_start`` (bytes).

    Raises
    ------
    InputError
        Not a C3D file, or a header declaring more data than the file holds.
    """
    if not os.path.isfile(path):
        raise InputError(f"{path}: no such file")
    size = os.path.getsize(path)
    with open(path, "rb") as fh:
        head = fh.read(_C3D_HEADER)
    if len(head) < _C3D_HEADER or head[1] != 0x50:
        raise InputError(f"{path}: not a C3D file (no C3D header)")
    for endian in "<>":  # Intel/DEC files are little-endian, MIPS big-endian
        param_block, _, points, analog, first, last = struct.unpack(endian + "BBHHHH", head[:10])
        scale, = struct.unpack(endian + "f", head[12:16])
        data_block, = struct.unpack(endian + "H", head[16:18])
        if 0 < data_block and first <= last + 1 and np.isfinite(scale):
            break
    else:
        raise InputError(f"{path}: implausible C3D header")
    frames = last - first + 1
    word = 4 if scale < 0 else 2
    data_start = (data_block - 1) * 512
    need = data_start + frames * (4 * points + analog) * word
    if param_block < 1 or data_start >= size + 1 or need > size:
        raise InputError(f"{path}: header declares {frames} frames of {points} points and {analog} analog values "
                         f"({need} bytes) but the file has {size} bytes (truncated or corrupt)")
    return {"points": points, "analog": analog, "frames": frames, "float": scale < 0, "data_start": data_start}


def read_c3d_markers(path, names: list[str]) -> tuple[np.ndarray, np.ndarray]:
    """Marker trajectories of ``names`` from a C3D file (ezc3d), in metres.

    Returns
    -------
    time : (F,) array, s, from frame 0 of the file
    points : (F, K, 3) array, m; NaN where a marker is missing (residual < 0 or NaN)
    """
    import ezc3d

    path = os.fspath(path)
    check_c3d_header(path)
    try:
        c = ezc3d.c3d(path, extract_forceplat_data=False)
    except Exception as exc:  # ezc3d raises plain RuntimeError/IOError on malformed files
        raise InputError(f"{path}: cannot read C3D ({exc})") from None
    point = c["parameters"]["POINT"]
    labels = [str(s).strip() for s in point["LABELS"]["value"]]
    missing = [n for n in names if n not in labels]
    if missing:
        raise InputError(f"{path}: no marker {missing[0]!r} (labels: {', '.join(labels)})")
    unit = str(point["UNITS"]["value"][0]).strip() if "UNITS" in point and point["UNITS"]["value"] else "mm"
    if unit not in LENGTH_UNITS:
        raise InputError(f"{path}: POINT:UNITS {unit!r}, expected one of {', '.join(LENGTH_UNITS)}")
    rate = float(point["RATE"]["value"][0])
    if not rate > 0:
        raise InputError(f"{path}: POINT:RATE {rate}, expected a positive rate")
    idx = [labels.index(n) for n in names]
    xyz = np.asarray(c["data"]["points"], dtype=float)[:3, idx, :] * LENGTH_UNITS[unit]     # (3, K, F)
    residual = np.asarray(c["data"]["meta_points"]["residuals"], dtype=float)[0, idx, :]
    pts = np.transpose(xyz, (2, 1, 0)).copy()
    pts[(residual.T < 0) | ~np.all(np.isfinite(pts), axis=2)] = np.nan
    first = int(c["header"]["points"]["first_frame"])
    return (first + np.arange(pts.shape[0])) / rate, pts


# --------------------------------------------------------------------------- poses


#: Window of the markers' smoothing [s]: a local quadratic fit (Savitzky-Golay, with missing samples
#: left out) over 0.15 s passes movement below about 8 Hz and cuts marker noise to about a third
#: (its effect on p_tb is the trunk cluster's rotation noise times the hand's distance).
SMOOTHING_WINDOW_S = 0.15


def smooth_markers(t: np.ndarray, points: np.ndarray, window: float = SMOOTHING_WINDOW_S) -> np.ndarray:
    """Each marker coordinate smoothed by a local quadratic fit over ``window``; missing samples are left out.

    A sample stays NaN where it was missing: smoothing never fills a dropout.

    Parameters
    ----------
    t : (F,) array, s
    points : (F, K, 3) array, NaN where missing
    """
    dt = float(np.median(np.diff(t)))
    half = max(1, int(round(0.5 * window / dt)))
    if 2 * half + 1 > points.shape[0]:
        return points.copy()
    tau = np.arange(-half, half + 1, dtype=float)
    valid = np.isfinite(points)
    x = np.where(valid, points, 0.0)
    m = valid.astype(float)

    def conv(a, kernel):  # along axis 0, same length, zero outside
        out = np.zeros_like(a)
        for j, k in enumerate(kernel):
            shift = j - half
            if shift >= 0:
                out[: a.shape[0] - shift] += k * a[shift:]
            else:
                out[-shift:] += k * a[: a.shape[0] + shift]
        return out

    S = [conv(m, tau**k) for k in range(5)]
    Y = [conv(x, tau**k) for k in range(3)]
    A = np.stack([np.stack([S[i + j] for j in range(3)], -1) for i in range(3)], -2)   # (..., 3, 3)
    b = np.stack(Y, -1)
    out = np.full(points.shape, np.nan)
    ok = valid & (S[0] >= 5)
    out[ok] = np.linalg.solve(A[ok], b[ok][..., None])[..., 0, 0]   # the fit's value at tau = 0
    return out


def cluster_poses(points: np.ndarray, cluster: Cluster) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rigid pose of a cluster per frame: p_o (F, 3) of frame c's origin, q_oc (F, 4).

    Frames with fewer than three visible markers are NaN rows.
    """
    F = points.shape[0]
    p = np.full((F, 3), np.nan)
    q = np.full((F, 4), np.nan)
    visible = np.all(np.isfinite(points), axis=2)
    for k in np.flatnonzero(visible.sum(axis=1) >= 3):
        v = visible[k]
        a, b = cluster.positions[v], points[k, v]
        ca, cb = a.mean(axis=0), b.mean(axis=0)
        R = nearest_rotation((b - cb).T @ (a - ca))      # R_oc: b = R a + t
        p[k] = cb - R @ ca
        q[k] = rot_to_quat(R)
    return p, q


#: Baseline of the clusters' angular velocity [s]: a difference of poses over one optical frame
#: amplifies marker noise (0.3 mm on a 5 cm cluster is 0.3 deg: 0.5 rad/s at 100 Hz); over this
#: span it is a tenth of that, while seated movements change their rate little within it.
RATE_SPAN_S = 0.05


def _body_rate(t: np.ndarray, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Angular velocity in the body frame from orientations RATE_SPAN_S apart, at their midpoints."""
    k = max(1, int(round(RATE_SPAN_S / float(np.median(np.diff(t))))))
    dq = quat_mul(quat_conj(q[:-k]), q[k:])
    dq = np.where(dq[:, :1] < 0, -dq, dq)
    with np.errstate(invalid="ignore"):
        w = quat_to_rotvec(dq) / (t[k:] - t[:-k])[:, None]
    return 0.5 * (t[:-k] + t[k:]), w


def _rate_fit(t_ref, q_oc, t_imu, gyr):
    """The rotation R_xc best mapping the cluster's mean-removed angular velocity ``a`` onto the
    gyroscope's ``b`` (Wahba's problem; a constant gyroscope bias drops out with the mean), and both."""
    tm, w_c = _body_rate(t_ref, q_oc)
    w_x = np.column_stack([np.interp(tm, t_imu, gyr[:, i], left=np.nan, right=np.nan) for i in range(3)])
    ok = np.all(np.isfinite(w_c), axis=1) & np.all(np.isfinite(w_x), axis=1)
    if ok.sum() < 20:
        raise InputError("c3d import: fewer than 20 frames where the cluster and its IMU overlap")
    a, b = w_c[ok] - w_c[ok].mean(axis=0), w_x[ok] - w_x[ok].mean(axis=0)
    return nearest_rotation(b.T @ a), a, b


def _rate_mismatch(t_ref, q_oc, t_imu, gyr) -> float:
    """Mean squared mismatch of the gyroscope against the best-rotated cluster rate (for the offset's refinement)."""
    R, a, b = _rate_fit(t_ref, q_oc, t_imu, gyr)
    return float(np.mean((b - a @ R.T) ** 2))


def refine_offset(t_ref, clusters, recording: Recording, step: float) -> float:
    """The shift of ``t_ref`` (within +-2 ``step``) minimising both clusters' rate mismatch (vector rates,
    sharper than the angular-speed correlation that found the coarse offset)."""
    from scipy.optimize import minimize_scalar

    def cost(d):
        return sum(_rate_mismatch(t_ref + d, q, recording.time, g) for q, g in clusters)

    return float(minimize_scalar(cost, bounds=(-2 * step, 2 * step), method="bounded",
                                 options={"xatol": 1e-5}).x)


def imu_rotation(t_ref: np.ndarray, q_oc: np.ndarray, t_imu: np.ndarray, gyr: np.ndarray) -> tuple[np.ndarray, float]:
    """q_xc: the rotation mapping the cluster's angular velocity onto the gyroscope's, and its 1-sigma [rad].

    Wahba's problem on the mean-removed rates (a constant gyroscope bias drops
    out): the SVD solution, with the attitude uncertainty from the residual.
    """
    R, a, b = _rate_fit(t_ref, q_oc, t_imu, gyr)                          # b ~ R a: R_xc
    r = b - a @ R.T
    var = float(np.mean(r**2))
    # Attitude covariance of Wahba's problem: sigma^2 (sum |a|^2 I - a a^T)^-1.
    info = np.sum(np.einsum("ki,ki->k", a, a)) * np.eye(3) - a.T @ a
    sigma = float(np.sqrt(var * np.max(np.linalg.eigvalsh(np.linalg.inv(info)))))
    return rot_to_quat(R), sigma


def _heading_frame(rec: Recording, t: np.ndarray, q_ob: np.ndarray) -> tuple[np.ndarray, int]:
    """q_go from quasi-static samples: TRIAD of the base accelerometer and magnetometer 0 against (up, north)."""
    if rec.setup.mag_position.size == 0 or np.linalg.norm(rec.setup.mag_position[0]) > 0.05:
        return np.array([1.0, 0, 0, 0]), 0
    acc, mag = rec.base_acc, rec.mag[:, 0] @ quat_to_rot(rec.setup.mag_orientation[0]).T
    earth = 1.0 if rec.setup.mag_unit == "normalized" else rec.setup.earth_field_uT
    still = (np.abs(np.linalg.norm(acc, axis=1) - rec.setup.gravity) < 0.02 * rec.setup.gravity) & \
            (np.abs(np.linalg.norm(mag, axis=1) - earth) < 0.02 * earth) & \
            (np.linalg.norm(rec.base_gyr, axis=1) < 0.1)
    if still.sum() < 10:
        return np.array([1.0, 0, 0, 0]), 0
    up, m = acc[still], mag[still]
    z = up / np.linalg.norm(up, axis=1, keepdims=True)
    y = np.cross(z, m)
    y /= np.linalg.norm(y, axis=1, keepdims=True)
    x = np.cross(y, z)
    R_gb = np.stack([x, y, z], axis=1)          # rows: g's axes in frame b
    q_gb = rot_to_quat(R_gb)
    q_ob_s = interpolate_slerp(t, q_ob, rec.time[still])
    ok = np.all(np.isfinite(q_ob_s), axis=1)
    return average_quaternion(quat_mul(q_gb[ok], quat_conj(q_ob_s[ok]))), int(ok.sum())


def import_c3d(c3d_path, map_path, recording: Recording) -> C3dImport:
    """The recording with ``/reference`` from the C3D file's marker clusters.

    Raises
    ------
    InputError
        For a malformed file or map, missing markers, or too little overlap or motion to align.
    """
    if recording.trunk_only:
        raise InputError("--recording: a trunk-only recording (no /target); the C3D import aligns the trunk and "
                         "hand marker clusters to both IMUs")
    mm = read_marker_map(map_path)
    names = mm.trunk.markers + mm.hand.markers
    t_opt, pts = read_c3d_markers(c3d_path, names)
    K = len(mm.trunk.markers)
    pts = smooth_markers(t_opt, pts)
    p_ob, q_ob = cluster_poses(pts[:, :K], mm.trunk)     # trunk cluster frame c_b in o
    p_oh, q_oh = cluster_poses(pts[:, K:], mm.hand)
    report = [f"{c3d_path}: {t_opt.size} frames at {1 / np.median(np.diff(t_opt)):.1f} Hz"]
    for name, q in (("trunk", q_ob), ("hand", q_oh)):
        lost = int(np.sum(~np.isfinite(q[:, 0])))
        report.append(f"  {name} cluster: {lost} frames with fewer than 3 markers (NaN rows)")
    # Clock: the hand's angular speed is the same whatever the constant frame rotations.
    t0 = recording.time[0] + mm.offset_guess
    prelim = Reference(time=t_opt + t0, p_tb=np.zeros((t_opt.size, 3)),
                       q_bt=quat_mul(quat_conj(q_ob), q_oh), q_gb=q_ob)
    offset = estimate_time_offset(recording, prelim, max_offset=mm.max_offset)
    t = t_opt + t0 + offset
    fine = refine_offset(t, [(q_ob, recording.base_gyr), (q_oh, recording.target_gyr)], recording, recording.dt)
    offset += fine
    t = t + fine
    q_bc, s_b = imu_rotation(t, q_ob, recording.time, recording.base_gyr)
    q_tc, s_t = imu_rotation(t, q_oh, recording.time, recording.target_gyr)
    # IMU frames in o: R_ob = R_oc R_cb, their origins at the clusters' imu_origin.
    q_o_base = quat_mul(q_ob, quat_conj(q_bc))
    q_o_hand = quat_mul(q_oh, quat_conj(q_tc))
    pb = p_ob + np.einsum("nij,j->ni", quat_to_rot(q_ob), mm.trunk.imu_origin)
    ph = p_oh + np.einsum("nij,j->ni", quat_to_rot(q_oh), mm.hand.imu_origin)
    R_o_base = quat_to_rot(q_o_base)
    p_tb = np.einsum("nji,nj->ni", R_o_base, ph - pb)
    q_bt = quat_mul(quat_conj(q_o_base), q_o_hand)
    q_go, n_static = _heading_frame(recording, t, q_o_base)
    q_gb = quat_mul(np.broadcast_to(q_go, q_o_base.shape), q_o_base)
    lost = ~(np.all(np.isfinite(p_tb), axis=1) & np.all(np.isfinite(q_bt), axis=1))
    p_tb[lost] = np.nan
    q_bt[lost] = np.nan
    q_gb[~np.all(np.isfinite(q_gb), axis=1)] = np.nan
    for q in (q_bt, q_gb):
        ok = np.isfinite(q[:, 0])
        q[ok] = np.where(q[ok, :1] < 0, -q[ok], q[ok]) / np.linalg.norm(q[ok], axis=1, keepdims=True)
    ref = Reference(time=t, p_tb=p_tb, q_bt=q_bt, q_gb=q_gb)
    out = Recording(time=recording.time, base_acc=recording.base_acc, base_gyr=recording.base_gyr,
                    target_acc=recording.target_acc, target_gyr=recording.target_gyr, mag=recording.mag,
                    setup=recording.setup, reference=ref,
                    attrs={**recording.attrs, "reference_source": os.path.abspath(os.fspath(c3d_path))})
    report += [f"  clock offset {offset * 1e3:+.1f} ms (optical time 0 at {t[0] - t_opt[0]:.4f} s of the recording)",
               f"  trunk cluster to base IMU: q_bc = [{', '.join(f'{v:.5f}' for v in q_bc)}] "
               f"(1-sigma {np.rad2deg(s_b):.3f} deg)",
               f"  hand cluster to hand IMU: q_tc = [{', '.join(f'{v:.5f}' for v in q_tc)}] "
               f"(1-sigma {np.rad2deg(s_t):.3f} deg)",
               f"  optical frame heading from {n_static} quasi-static samples" if n_static
               else "  optical frame heading not found (no quasi-static samples): q_gb in the optical frame"]
    return C3dImport(recording=out, time_offset=offset, q_cb=q_bc, q_ct=q_tc, q_go=q_go, report=report)


__all__ = ["MarkerMap", "C3dImport", "check_c3d_header", "cluster_poses", "import_c3d", "read_c3d_markers",
           "read_marker_map"]
