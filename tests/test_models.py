"""Every model Jacobian against central differences on the manifold, at random states."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import numeric_jacobian, random_rotation, rot_right
from fgtrack.models import constraints, inertial, kinematics, magnetic, stillness
from fgtrack.rotations import (exp_so3, log_so3, quat_mul, quat_to_rot, quat_to_rotvec, right_jacobian,
                               rot_to_quat, rotation_angle, rotvec_to_quat)

def random_params(rng, L=4):
    return magnetic.MagneticParams(
        mag_position=rng.uniform(-0.15, 0.15, size=(L, 3)),
        mag_rotation=random_rotation(rng, L),
        magnet_position=rng.uniform(-0.05, 0.05, 3),
        magnet_rotation=random_rotation(rng),
        magnet_moment=rng.normal(size=3) * 0.3,
        field_scale=0.1 / 49.0,
        moment_scale=rng.uniform(0.9, 1.1),
        calibration=np.eye(3) + 0.01 * rng.normal(size=(L, 3, 3)),
    )


# --- rotations: conventions ---------------------------------------------------------------

def test_quaternion_convention_matches_scipy_hamilton_scalar_first():
    rng = np.random.default_rng(0)
    q = rng.normal(size=(50, 4))
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    R_scipy = Rotation.from_quat(q, scalar_first=True).as_matrix()
    np.testing.assert_allclose(quat_to_rot(q), R_scipy, atol=1e-12)
    q_back = rot_to_quat(R_scipy)
    np.testing.assert_allclose(np.abs(np.sum(q_back * q, axis=1)), 1.0, atol=1e-12)
    # Hamilton product composes like matrices: R(a*b) = R(a) R(b)
    a, b = q[:25], q[25:]
    np.testing.assert_allclose(quat_to_rot(quat_mul(a, b)), quat_to_rot(a) @ quat_to_rot(b), atol=1e-12)


def test_exp_log_and_right_jacobian():
    rng = np.random.default_rng(1)
    phi = rng.normal(size=(30, 3))
    phi *= (rng.uniform(0, 3.0, 30) / np.linalg.norm(phi, axis=1))[:, None]
    np.testing.assert_allclose(log_so3(exp_so3(phi)), phi, atol=1e-10)
    np.testing.assert_allclose(quat_to_rotvec(rotvec_to_quat(phi)), phi, atol=1e-10)
    np.testing.assert_allclose(exp_so3(phi), Rotation.from_rotvec(phi).as_matrix(), atol=1e-12)
    for p in phi[:5]:
        Jn = numeric_jacobian(lambda x: log_so3(exp_so3(p).T @ exp_so3(x)), p)
        np.testing.assert_allclose(Jn, right_jacobian(p), atol=1e-6)
    R = random_rotation(rng, 10)
    d = 1e-9 * rng.normal(size=(10, 3))
    np.testing.assert_allclose(rotation_angle(R, R @ exp_so3(d)), np.linalg.norm(d, axis=1), rtol=1e-4)


# --- magnetic -----------------------------------------------------------------------------

def test_dipole_model_matches_magpylib_dipole():
    magpylib = pytest.importorskip("magpylib")
    rng = np.random.default_rng(2)
    m = rng.normal(size=3)
    obs = rng.uniform(-0.5, 0.5, size=(40, 3))
    obs = obs[np.linalg.norm(obs, axis=1) > 0.03]
    B_T = magpylib.misc.Dipole(moment=m).getB(obs)
    ours = magnetic.dipole_field(obs, np.broadcast_to(m, obs.shape), scale=1e-7)
    np.testing.assert_allclose(ours, B_T, rtol=1e-9, atol=0)


@pytest.mark.parametrize("seed", range(8))
def test_magnetometer_jacobians(seed):
    rng = np.random.default_rng(seed)
    P = random_params(rng)
    p = rng.uniform(-0.3, 0.3, 3) + np.array([0, 0, 0.25])
    R_bt, R_gb = random_rotation(rng), random_rotation(rng)
    B = rng.normal(size=3)
    y, J = magnetic.magnetometer_model(p, R_bt, R_gb, B, P, jacobians=True)
    assert y.shape == (4, 3)
    f = lambda **kw: magnetic.magnetometer_model(kw.get("p", p), kw.get("R_bt", R_bt), kw.get("R_gb", R_gb),
                                                 kw.get("B", B), kw.get("P", P))
    checks = {
        "p_tb": numeric_jacobian(lambda x: f(p=x), p),
        "theta_bt": numeric_jacobian(lambda x: f(R_bt=x), R_bt, rot_right, 3),
        "theta_gb": numeric_jacobian(lambda x: f(R_gb=x), R_gb, rot_right, 3),
        "earth_field": numeric_jacobian(lambda x: f(B=x), B),
    }

    def with_param(name, value):
        kw = {k: getattr(P, k) for k in P.__dataclass_fields__}
        kw[name] = value
        return f(P=magnetic.MagneticParams(**kw))

    checks["moment_scale"] = numeric_jacobian(lambda x: with_param("moment_scale", x[0]), np.array([P.moment_scale]))
    checks["magnet_moment"] = numeric_jacobian(lambda x: with_param("magnet_moment", x), P.magnet_moment)
    checks["magnet_position"] = numeric_jacobian(lambda x: with_param("magnet_position", x), P.magnet_position)
    for name, Jn in checks.items():
        np.testing.assert_allclose(getattr(J, name), Jn, rtol=1e-5, atol=1e-7, err_msg=name)
    for l in range(4):
        def f_pl(x, l=l):
            pos = P.mag_position.copy()
            pos[l] = x
            return with_param("mag_position", pos)[l]
        np.testing.assert_allclose(J.mag_position[l], numeric_jacobian(f_pl, P.mag_position[l]), rtol=1e-5, atol=1e-7)

        def f_A(x, l=l):
            A = P.calibration.copy()
            A[l] = x.reshape(3, 3)
            return with_param("calibration", A)[l]
        np.testing.assert_allclose(J.calibration[l], numeric_jacobian(f_A, P.calibration[l].ravel()), rtol=1e-5, atol=1e-7)


def test_magnetometer_model_vectorised_over_samples():
    rng = np.random.default_rng(9)
    P = random_params(rng, L=3)
    n = 5
    p = rng.uniform(-0.3, 0.3, (n, 3)) + 0.3
    R_bt, R_gb = random_rotation(rng, n), random_rotation(rng, n)
    B = rng.normal(size=(n, 3))
    y, J = magnetic.magnetometer_model(p, R_bt, R_gb, B, P, jacobians=True)
    assert y.shape == (n, 3, 3) and J.theta_bt.shape == (n, 3, 3, 3) and J.calibration.shape == (n, 3, 3, 9)
    for i in range(n):
        yi, Ji = magnetic.magnetometer_model(p[i], R_bt[i], R_gb[i], B[i], P, jacobians=True)
        np.testing.assert_allclose(y[i], yi, rtol=1e-13)
        np.testing.assert_allclose(J.theta_gb[i], Ji.theta_gb, rtol=1e-13)
        np.testing.assert_allclose(J.moment_scale[i], Ji.moment_scale, rtol=1e-13)


def test_far_magnet_leaves_earth_field_only():
    rng = np.random.default_rng(3)
    P = random_params(rng, L=2)
    P.calibration = np.tile(np.eye(3), (2, 1, 1))
    R_gb = random_rotation(rng)
    B = np.array([0.4, 0.0, -0.9])
    y = magnetic.magnetometer_model(np.array([1e3, 0, 0]), np.eye(3), R_gb, B, P)
    expected = np.einsum("lji,j->li", P.mag_rotation, R_gb.T @ B)
    np.testing.assert_allclose(y, expected, atol=1e-12)


# --- inertial -----------------------------------------------------------------------------

@pytest.mark.parametrize("seed", range(5))
def test_inclination_jacobians(seed):
    rng = np.random.default_rng(seed)
    R_gb, R_bt = random_rotation(rng), random_rotation(rng)
    b = rng.normal(size=3) * 0.05
    h, H_gb, H_bt, H_b = inertial.inclination_model(R_gb, 9.81, bias=b, jacobians=True)
    assert H_bt is None
    np.testing.assert_allclose(H_gb, numeric_jacobian(lambda R: inertial.inclination_model(R, 9.81, bias=b), R_gb, rot_right, 3), atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(h - b), 9.81)
    h, H_gb, H_bt, _ = inertial.inclination_model(R_gb, 9.81, R_bt=R_bt, jacobians=True)
    np.testing.assert_allclose(H_gb, numeric_jacobian(lambda R: inertial.inclination_model(R, 9.81, R_bt=R_bt), R_gb, rot_right, 3), atol=1e-6)
    np.testing.assert_allclose(H_bt, numeric_jacobian(lambda R: inertial.inclination_model(R_gb, 9.81, R_bt=R), R_bt, rot_right, 3), atol=1e-6)
    # a still unit reads +g along the global up axis
    np.testing.assert_allclose(inertial.inclination_model(np.eye(3), 9.81), [0, 0, 9.81])


def test_relative_accelerometer_jacobian():
    rng = np.random.default_rng(4)
    R_bt = random_rotation(rng)
    y_b = rng.normal(size=3) * 5
    h, H, Hb = inertial.relative_accelerometer_model(R_bt, y_b, jacobians=True)
    np.testing.assert_allclose(H, numeric_jacobian(lambda R: inertial.relative_accelerometer_model(R, y_b), R_bt, rot_right, 3), atol=1e-6)
    np.testing.assert_allclose(h, R_bt.T @ y_b)


# --- constraints --------------------------------------------------------------------------

def test_zero_velocity_and_volume():
    h, H = constraints.zero_velocity_model(np.array([1.0, 2, 3]), jacobians=True)
    np.testing.assert_array_equal(H, np.eye(3))
    vol = constraints.MeasurementVolume(center=[0, 0, 0.2], half_size=0.5)
    assert vol.contains([0.1, 0.1, 0.3]) and not vol.contains([0.0, 0.0, 0.8])
    e, He = vol.excess(np.array([0.7, -0.2, -0.4]), jacobians=True)
    np.testing.assert_allclose(e, [0.2, 0.0, -0.1])
    np.testing.assert_allclose(He, numeric_jacobian(vol.excess, np.array([0.7, -0.2, -0.4])), atol=1e-6)


# --- kinematics ---------------------------------------------------------------------------

@pytest.mark.parametrize("full", [True, False])
def test_relative_acceleration_jacobians(full):
    rng = np.random.default_rng(5)
    p, v = rng.normal(size=3) * 0.3, rng.normal(size=3)
    R_bt = random_rotation(rng)
    f_t, f_b = rng.normal(size=3) * 3, rng.normal(size=3) * 3
    w_b, wdot = rng.normal(size=3), rng.normal(size=3) * 3
    a, J = kinematics.relative_acceleration(p, v, R_bt, f_t, f_b, w_b, wdot, full, jacobians=True)
    f = lambda **kw: kinematics.relative_acceleration(kw.get("p", p), kw.get("v", v), kw.get("R", R_bt),
                                                      f_t - kw.get("ba", 0), f_b, w_b - kw.get("bg", 0), wdot, full)
    np.testing.assert_allclose(J.p, numeric_jacobian(lambda x: f(p=x), p), atol=1e-6)
    np.testing.assert_allclose(J.v, numeric_jacobian(lambda x: f(v=x), v), atol=1e-6)
    np.testing.assert_allclose(J.theta_bt, numeric_jacobian(lambda x: f(R=x), R_bt, rot_right, 3), atol=1e-6)
    np.testing.assert_allclose(J.target_acc_bias, numeric_jacobian(lambda x: f(ba=x), np.zeros(3)), atol=1e-6)
    np.testing.assert_allclose(J.base_gyr_bias, numeric_jacobian(lambda x: f(bg=x), np.zeros(3)), atol=1e-6)


def test_rotating_frame_terms_size():
    # Trunk turning at 1.5 rad/s about its long axis, hand 0.3 m away: about 0.7 m/s^2 centripetal.
    w = np.array([0.0, 0.0, 1.5])
    p = np.array([0.3, 0.0, 0.0])
    full = kinematics.relative_acceleration(p, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), w, np.zeros(3), True)
    paper = kinematics.relative_acceleration(p, np.zeros(3), np.eye(3), np.zeros(3), np.zeros(3), w, np.zeros(3), False)
    np.testing.assert_allclose(np.linalg.norm(full - paper), 0.675, rtol=1e-12)


def test_error_angle_dynamics_of_relative_orientation():
    """The documented error dynamics: d(dtheta_bt)/dt = -[w_t]x dtheta - db_gt + R_bt^T db_gb."""
    rng = np.random.default_rng(6)
    R_bt = random_rotation(rng)
    w_t, w_b = rng.normal(size=3), rng.normal(size=3)
    dt = 1e-6
    d0 = rng.normal(size=3) * 1e-3
    nominal = R_bt @ exp_so3(dt * kinematics.relative_angular_velocity(R_bt, w_t, w_b))
    R_true = R_bt @ exp_so3(d0)
    true1 = R_true @ exp_so3(dt * kinematics.relative_angular_velocity(R_true, w_t, w_b))
    d1 = log_so3(nominal.T @ true1)
    from fgtrack.rotations import skew
    np.testing.assert_allclose((d1 - d0) / dt, -skew(w_t) @ d0, atol=5e-6)


# --- stillness ----------------------------------------------------------------------------

def test_glrt_false_alarm_rate_matches_design():
    rng = np.random.default_rng(7)
    opts = stillness.GlrtOptions(window=9, sigma_acc=0.02, sigma_gyr=0.002, false_alarm=0.05)
    n = 40000
    R = random_rotation(rng)
    acc = R.T @ np.array([0, 0, 9.81]) + rng.normal(size=(n, 3)) * opts.sigma_acc
    gyr = rng.normal(size=(n, 3)) * opts.sigma_gyr
    still = stillness.detect_still(acc, gyr, 9.81, opts)
    valid = np.isfinite(stillness.glrt_statistic(acc, gyr, 9.81, opts))
    rate = 1.0 - still[valid].mean()
    assert 0.04 < rate < 0.06
    # moving data is detected as moving
    acc_moving = acc + np.array([0.5, 0, 0]) * np.sin(np.arange(n) / 5)[:, None]
    assert stillness.detect_still(acc_moving, gyr, 9.81, opts)[valid].mean() < 0.5


def test_glrt_judges_windows_on_their_valid_samples_and_is_causal():
    opts = stillness.GlrtOptions(window=5, causal=True)          # judged with >= 3 of 5 valid
    acc = np.tile([0, 0, 9.81], (30, 1))
    gyr = np.zeros((30, 3))
    acc[10] = np.nan                                             # one lost sample: its windows still judged
    acc[20:23] = np.nan                                          # three lost: windows with < 3 valid are not
    T = stillness.glrt_statistic(acc, gyr, 9.81, opts)
    assert np.all(np.isinf(T[:4])) and np.all(np.abs(T[4:20]) < 1e-9)
    assert np.all(np.isinf(T[22:25])) and np.all(np.abs(T[[20, 21, 25, 26]]) < 1e-9)
    assert stillness.detect_still(acc, gyr, 9.81, opts)[10:15].all()


def test_glrt_false_alarm_rate_holds_with_lost_samples():
    # With c valid samples of W the threshold is that of a c-sample window: the design rate holds.
    rng = np.random.default_rng(8)
    opts = stillness.GlrtOptions(window=9, sigma_acc=0.02, sigma_gyr=0.002, false_alarm=0.05)
    n = 40000
    acc = np.array([0, 0, 9.81]) + rng.normal(size=(n, 3)) * opts.sigma_acc
    gyr = rng.normal(size=(n, 3)) * opts.sigma_gyr
    lost = rng.random(n) < 0.2
    acc[lost] = np.nan
    T = stillness.glrt_statistic(acc, gyr, 9.81, opts)
    judged = np.isfinite(T)
    assert judged.mean() > 0.95
    rate = 1.0 - stillness.detect_still(acc, gyr, 9.81, opts)[judged].mean()
    assert 0.04 < rate < 0.06




# --- compiled single-sample kernels (the EKF's forms): central differences of the kernel itself --


def _mag_kernel(p, R_bt, R_gb, B, P):
    L = P.n_mag
    out = [np.empty((L, 3)), np.empty((L, 3))] + [np.empty((L, 3, 3)) for _ in range(4)] + [np.empty((L, 3)),
                                                                                          np.empty((L, 3))] \
        + [np.empty((L, 3, 3))]
    magnetic.magnetometer_kernel(p, R_bt, R_gb, B, P.mag_position, P.mag_rotation, P.calibration,
                                 P.magnet_rotation @ P.magnet_moment, P.magnet_position, P.field_scale,
                                 P.moment_scale, *out)
    return out


@pytest.mark.parametrize("seed", range(4))
def test_magnetometer_kernel_jacobians(seed):
    rng = np.random.default_rng(100 + seed)
    P = random_params(rng)
    p = rng.uniform(-0.3, 0.3, 3) + np.array([0, 0, 0.25])
    R_bt, R_gb, B = random_rotation(rng), random_rotation(rng), rng.normal(size=3)
    y, earth, d_p, d_bt, d_gb, d_B, d_s, zl, d_mb = _mag_kernel(p, R_bt, R_gb, B, P)
    f = lambda p=p, R_bt=R_bt, R_gb=R_gb, B=B, P=P: _mag_kernel(p, R_bt, R_gb, B, P)[0]
    np.testing.assert_allclose(d_p, numeric_jacobian(lambda x: f(p=x), p), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(d_bt, numeric_jacobian(lambda x: f(R_bt=x), R_bt, rot_right, 3), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(d_gb, numeric_jacobian(lambda x: f(R_gb=x), R_gb, rot_right, 3), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(d_B, numeric_jacobian(lambda x: f(B=x), B), rtol=1e-5, atol=1e-7)

    def scaled(s):
        Q = magnetic.MagneticParams(**{**{k: getattr(P, k) for k in P.__dataclass_fields__}, "moment_scale": s})
        return f(P=Q)
    np.testing.assert_allclose(d_s, numeric_jacobian(lambda x: scaled(x[0]), np.array([P.moment_scale]))[..., 0],
                               rtol=1e-5, atol=1e-7)
    for l in range(P.n_mag):
        def f_A(x, l=l):
            A = P.calibration.copy()
            A[l] = x.reshape(3, 3)
            Q = magnetic.MagneticParams(**{**{k: getattr(P, k) for k in P.__dataclass_fields__}, "calibration": A})
            return f(P=Q)[l]
        d_A = np.zeros((3, 9))
        for i in range(3):
            d_A[i, 3 * i:3 * i + 3] = zl[l]
        np.testing.assert_allclose(d_A, numeric_jacobian(f_A, P.calibration[l].ravel()), rtol=1e-5, atol=1e-7)
    # the far-field split: earth part plus the moment scale times the magnet's part per unit scale
    np.testing.assert_allclose(y, earth + P.moment_scale * d_s, rtol=1e-12, atol=1e-14)
    # and the vectorised model is the same function
    np.testing.assert_allclose(y, magnetic.magnetometer_model(p, R_bt, R_gb, B, P), rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(earth, magnetic.earth_field_reading(R_gb, B, P), rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("seed", range(3))
def test_inclination_and_relative_accelerometer_kernel_jacobians(seed):
    rng = np.random.default_rng(200 + seed)
    R_gb, R_bt, b = random_rotation(rng), random_rotation(rng), rng.normal(size=3) * 0.05
    f_b = rng.normal(size=3) * 5

    def incl(R_gb, R_bt, target):
        h, H_gb, H_bt = np.empty(3), np.empty((3, 3)), np.empty((3, 3))
        inertial.inclination_kernel(R_gb, 9.81, R_bt, b, target, h, H_gb, H_bt)
        return h, H_gb, H_bt

    h, H_gb, _ = incl(R_gb, R_bt, False)
    np.testing.assert_allclose(h, inertial.inclination_model(R_gb, 9.81), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(H_gb, numeric_jacobian(lambda R: incl(R, R_bt, False)[0], R_gb, rot_right, 3), atol=1e-6)
    h, H_gb, H_bt = incl(R_gb, R_bt, True)
    np.testing.assert_allclose(h, inertial.inclination_model(R_gb, 9.81, R_bt, b), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(H_gb, numeric_jacobian(lambda R: incl(R, R_bt, True)[0], R_gb, rot_right, 3), atol=1e-6)
    np.testing.assert_allclose(H_bt, numeric_jacobian(lambda R: incl(R_gb, R, True)[0], R_bt, rot_right, 3), atol=1e-6)

    def rel(R_bt):
        h, H = np.empty(3), np.empty((3, 3))
        inertial.relative_accelerometer_kernel(R_bt, f_b, b, h, H)
        return h, H

    h, H = rel(R_bt)
    np.testing.assert_allclose(h, inertial.relative_accelerometer_model(R_bt, f_b, b), rtol=1e-14, atol=1e-14)
    np.testing.assert_allclose(H, numeric_jacobian(lambda R: rel(R)[0], R_bt, rot_right, 3), atol=1e-6)


def test_volume_and_noise_kernels_match_the_models():
    from fgtrack.models.noise import NoiseParameters, magnetometer_sigma, magnetometer_variance

    vol = constraints.MeasurementVolume(center=[0, 0, 0.2], half_size=0.5)
    for p in ([0.1, 0.1, 0.3], [0.0, 0.0, 0.8], [np.nan, 0.0, 0.0], [-0.5, 0.7, 0.2]):
        p = np.array(p)
        assert constraints.inside_kernel(p, vol.center, vol.half_size) == bool(vol.contains(p))
    rng = np.random.default_rng(5)
    e, m = rng.normal(size=3), rng.normal(size=3)
    nz, k = NoiseParameters(), 1 / 49.0
    var = magnetometer_variance(e @ e, m @ m, (nz.mag_noise_uT * k) ** 2, nz.mag_earth_relative**2,
                                nz.mag_magnet_relative**2)
    np.testing.assert_allclose(var, magnetometer_sigma(e, m, nz, k) ** 2, rtol=1e-14)


@pytest.mark.parametrize("full", [True, False])
def test_strapdown_kernel_integrates_a_known_motion(full):
    # Constant rates and forces: the orientations follow Exp exactly, the position the trapezoid rule,
    # and halving the step changes the result at second order.
    rng = np.random.default_rng(8)
    p, v, R_bt, R_gb = rng.normal(size=3) * 0.3, rng.normal(size=3) * 0.3, random_rotation(rng), random_rotation(rng)
    w_b = rng.normal(size=3)
    u = kinematics.ImuPair(f_b=rng.normal(size=3), w_b=w_b, f_t=rng.normal(size=3), w_t=rng.normal(size=3))
    T = 0.05
    _, _, _, R_gb1 = kinematics.strapdown_step(p, v, R_bt, R_gb, u, u, T, full)
    np.testing.assert_allclose(R_gb1, R_gb @ exp_so3(T * w_b), atol=1e-14)

    def run(n):
        s = (p, v, R_bt, R_gb)
        for _ in range(n):
            s = kinematics.strapdown_step(*s, u, u, T / n, full)
        return s
    e1 = np.linalg.norm(run(1)[0] - run(64)[0])
    e2 = np.linalg.norm(run(2)[0] - run(64)[0])
    assert e2 < 0.4 * e1


def test_earth_field_reading_is_the_model_without_the_magnet():
    rng = np.random.default_rng(7)
    P = random_params(rng)
    R_gb, B = random_rotation(rng, 5), rng.normal(size=(5, 3))
    no_magnet = magnetic.MagneticParams(**{**{k: getattr(P, k) for k in P.__dataclass_fields__}, "moment_scale": 0.0})
    y = magnetic.magnetometer_model(rng.normal(size=(5, 3)), random_rotation(rng, 5), R_gb, B, no_magnet)
    np.testing.assert_allclose(magnetic.earth_field_reading(R_gb, B, P), y, rtol=1e-12, atol=1e-12)
    # one rotation and field for all: broadcasts
    np.testing.assert_allclose(magnetic.earth_field_reading(R_gb[0], B[0], P), y[0], rtol=1e-12, atol=1e-12)
