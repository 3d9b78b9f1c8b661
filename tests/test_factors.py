"""Every factor's Jacobian (shape and values) against central differences on the manifold.

Random, well-conditioned states; the analytic Jacobian is read from the
linearised (whitened) factor and compared with differences of the whitened
error under ``Values.retract`` (right perturbation, Pose3 tangent [rot; trans]).
"""

from __future__ import annotations

import gtsam
import numpy as np
import pytest

from factors import keys
from factors.calibration import (CalibrationLayout, insert_initial, map_prior_covariance,
                                 prior_factors, read_params)
from factors.constraints import relative_zero_velocity_factor, volume_factor, zero_velocity_factor
from factors.inertial import inclination_factor, relative_accelerometer_factor
from factors.magnetometer import earth_field_3d, magnetometer_factor, magnetometer_noise
from factors.relative import relative_pose, relative_velocity
from fgtrack.smoother.calibration import calibration_extra, setup_sigmas
from fgtrack.models.constraints import MeasurementVolume
from fgtrack.models.magnetic import MagneticParams, magnetometer_model
from fgtrack.rotations import exp_so3, quat_to_rot
from fgtrack.types import Setup


def _rand_rot(rng):
    return gtsam.Rot3(exp_so3(rng.uniform(-2.0, 2.0, 3)))


def _setup(n_mag=4):
    return Setup(
        mag_position=np.array([[0.0, 0.0, 0.0], [0.12, 0.0, 0.01], [0.0, -0.13, 0.0], [0.11, -0.12, 0.02]])[:n_mag],
        magnet_position=np.array([0.01, -0.02, 0.015]),
        magnet_moment=np.array([0.1, -0.2, 0.9]),
        earth_field_uT=50.0,
        mag_orientation=np.array([[1, 0, 0, 0], [0.999, 0.02, -0.03, 0.01], [0.998, -0.05, 0.01, 0.02],
                                  [1, 0, 0, 0]])[:n_mag] / np.linalg.norm(
            np.array([[1, 0, 0, 0], [0.999, 0.02, -0.03, 0.01], [0.998, -0.05, 0.01, 0.02], [1, 0, 0, 0]]
                     )[:n_mag], axis=1, keepdims=True),
    )


def _state(rng, values, k=0):
    R_gb = _rand_rot(rng)
    p_b = rng.normal(0, 0.3, 3)
    p_tb = np.array([0.05, -0.06, 0.25]) + rng.normal(0, 0.03, 3)
    R_bt = _rand_rot(rng)
    trunk = gtsam.Pose3(R_gb, p_b)
    hand = gtsam.Pose3(R_gb.compose(R_bt), p_b + R_gb.matrix() @ p_tb)
    values.insert(keys.trunk_pose(k), trunk)
    values.insert(keys.hand_pose(k), hand)
    return trunk, hand


def _numeric(factor, values, eps=1e-6):
    """Central differences of the whitened error w.r.t. each key's tangent."""
    out = []
    zero = values.zeroVectors()
    for key in factor.keys():
        d = zero.at(key).size
        J = np.zeros((factor.dim(), d))
        for i in range(d):
            cols = []
            for s in (+1, -1):
                delta = gtsam.VectorValues()
                for kk in values.keys():
                    v = np.zeros(zero.at(kk).size)
                    if kk == key:
                        v[i] = s * eps
                    delta.insert(kk, v)
                cols.append(factor.whitenedError(values.retract(delta)))
            J[:, i] = (cols[0] - cols[1]) / (2 * eps)
        out.append(J)
    return out


def _analytic(factor, values):
    A, _ = factor.linearize(values).jacobian()
    zero = values.zeroVectors()
    out, c = [], 0
    for key in factor.keys():
        d = zero.at(key).size
        out.append(A[:, c:c + d])
        c += d
    assert c == A.shape[1]
    return out


def _check(factor, values, rtol=1e-5, atol=1e-6):
    num = _numeric(factor, values)
    ana = _analytic(factor, values)
    for key, a, n in zip(factor.keys(), ana, num):
        assert a.shape == n.shape == (factor.dim(), values.zeroVectors().at(key).size)
        scale = max(1.0, np.max(np.abs(n)))
        np.testing.assert_allclose(a, n, rtol=rtol, atol=atol * scale, err_msg=keys.describe(key))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_relative_pose_and_velocity_jacobians(seed):
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    trunk, hand = _state(rng, values)
    v_b, v_t, w_b = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
    values.insert(keys.trunk_vel(0), v_b)
    values.insert(keys.hand_vel(0), v_t)
    factor = relative_zero_velocity_factor(keys.trunk_pose(0), keys.hand_pose(0), keys.trunk_vel(0),
                                           keys.hand_vel(0), w_b, sigma=0.1)
    _check(factor, values)
    rel = relative_pose(trunk, hand)
    np.testing.assert_allclose(rel.R_gb @ rel.p_tb + trunk.translation(), hand.translation(), atol=1e-12)
    # v_tb is d p_tb / dt: finite difference of a moving pair.
    dt = 1e-6
    W = w_b
    trunk2 = gtsam.Pose3(gtsam.Rot3(trunk.rotation().matrix() @ exp_so3(W * dt)), trunk.translation() + v_b * dt)
    hand2 = gtsam.Pose3(hand.rotation(), hand.translation() + v_t * dt)
    fd = (relative_pose(trunk2, hand2).p_tb - rel.p_tb) / dt
    np.testing.assert_allclose(relative_velocity(trunk, hand, v_b, v_t, w_b), fd, atol=1e-5)


@pytest.mark.parametrize("mode", ["none", "geometry", "full"])
@pytest.mark.parametrize("mags", [[0, 1, 2, 3], [1, 3]])
def test_magnetometer_factor_jacobians(mode, mags):
    rng = np.random.default_rng(len(mags) + len(mode))
    setup = _setup()
    values = gtsam.Values()
    trunk, hand = _state(rng, values)
    values.insert(keys.earth_field(2), np.array([0.4, -0.9]))
    layout = CalibrationLayout.of(setup_sigmas(setup), mode)
    insert_initial(values, setup, layout)
    # Move the calibration away from nominal so that every Jacobian term is exercised.
    if mode != "none":
        values.update(keys.MOMENT_SCALE, np.array([1.02]))
        for l in range(4):
            values.update(keys.mag_position(l), setup.mag_position[l] + rng.normal(0, 0.003, 3))
    if mode == "full":
        for l in range(4):
            values.update(keys.mag_calibration(l), rng.normal(0, 0.004, 9))
    params = MagneticParams.from_setup(setup)
    y = rng.normal(size=(len(mags), 3))
    factor = magnetometer_factor(0, 2, y, mags, params, layout, magnetometer_noise(np.full(len(mags), 0.01), None))
    assert factor.dim() == 3 * len(mags)
    _check(factor, values)
    # The residual is the model's prediction minus the reading, at the calibration in values.
    rel = relative_pose(trunk, hand)
    p = read_params(values, setup, layout).subset(mags)
    pred = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, earth_field_3d(values.atVector(keys.earth_field(2))), p)
    np.testing.assert_allclose(factor.unwhitenedError(values), (pred - y).ravel(), atol=1e-12)


def test_magnetometer_robust_noise_downweights_outlier():
    noise = magnetometer_noise(np.array([0.01, 0.02]), huber_k=1.5)
    assert noise.dim() == 6
    r = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])
    # Huber grows linearly: far less than the quadratic loss 0.5 (1/0.02)^2.
    assert noise.loss(noise.mahalanobisDistance(r)) < 0.5 * (1.0 / 0.02) ** 2 / 10


@pytest.mark.parametrize("seed", [0, 1])
def test_inclination_factor_jacobians(seed):
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    _state(rng, values)
    values.insert(keys.trunk_bias(0), gtsam.imuBias.ConstantBias(rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3)))
    f = inclination_factor(keys.hand_pose(0), keys.trunk_bias(0), rng.normal(size=3), 9.81, 0.05)
    _check(f, values)


def test_inclination_factor_zero_at_rest():
    values = gtsam.Values()
    R = gtsam.Rot3.RzRyRx(0.3, -0.2, 1.0)
    values.insert(keys.trunk_pose(0), gtsam.Pose3(R, np.zeros(3)))
    values.insert(keys.trunk_bias(0), gtsam.imuBias.ConstantBias(np.array([0.01, 0.02, 0.03]), np.zeros(3)))
    acc = R.matrix().T @ np.array([0, 0, 9.81]) + [0.01, 0.02, 0.03]
    f = inclination_factor(keys.trunk_pose(0), keys.trunk_bias(0), acc, 9.81, 0.05)
    np.testing.assert_allclose(f.unwhitenedError(values), 0, atol=1e-12)


@pytest.mark.parametrize("seed", [0, 1])
def test_relative_accelerometer_factor_jacobians(seed):
    rng = np.random.default_rng(seed)
    values = gtsam.Values()
    _state(rng, values)
    values.insert(keys.hand_bias(0), gtsam.imuBias.ConstantBias(rng.normal(0, 0.1, 3), rng.normal(0, 0.01, 3)))
    f = relative_accelerometer_factor(keys.trunk_pose(0), keys.hand_pose(0), keys.hand_bias(0),
                                      rng.normal(size=3), rng.normal(size=3) * 5, 0.1)
    _check(f, values)


def test_volume_factor_jacobians_inside_and_outside():
    rng = np.random.default_rng(5)
    values = gtsam.Values()
    trunk, hand = _state(rng, values)
    p_tb = relative_pose(trunk, hand).p_tb
    inside = volume_factor(keys.trunk_pose(0), keys.hand_pose(0), MeasurementVolume(p_tb, 0.5), 0.01)
    np.testing.assert_allclose(inside.unwhitenedError(values), 0)
    _check(inside, values)
    outside = volume_factor(keys.trunk_pose(0), keys.hand_pose(0), MeasurementVolume(p_tb + [0.3, -0.3, 0.0],
                                                                                     [0.1, 0.1, 0.5]), 0.01)
    e = outside.unwhitenedError(values)
    np.testing.assert_allclose(e, [-0.2, 0.2, 0.0], atol=1e-12)
    _check(outside, values)


def test_zero_velocity_factor_is_cpp_prior():
    f = zero_velocity_factor(keys.trunk_vel(3), 0.01)
    assert isinstance(f, gtsam.PriorFactorVector)
    values = gtsam.Values()
    values.insert(keys.trunk_vel(3), np.array([0.01, 0.0, 0.0]))
    np.testing.assert_allclose(f.error(values), 0.5)


def test_calibration_priors_and_readback():
    setup = _setup()
    setup.sigma = {"mag_gain": 0.01}
    layout = CalibrationLayout.of(setup_sigmas(setup), "full")
    assert layout == CalibrationLayout(True, True, True, True)
    graph = prior_factors(setup, layout, setup_sigmas(setup))
    assert graph.size() == 1 + 1 + 4 + 4
    values = gtsam.Values()
    insert_initial(values, setup, layout)
    assert graph.error(values) == pytest.approx(0.0)
    params = read_params(values, setup, layout)
    np.testing.assert_allclose(params.calibration, np.tile(np.eye(3), (4, 1, 1)))
    np.testing.assert_allclose(params.mag_rotation, quat_to_rot(setup.mag_orientation))
    extra = calibration_extra(params)
    assert extra["calibration/mag_gain"].shape == (4, 3, 3)
    cov = map_prior_covariance(0.004, 0.01)
    # Diagonal entries carry the gain only; a skew pair is anti-correlated by the rotation.
    assert cov[0, 0] == pytest.approx(0.004**2)
    assert cov[1, 1] == pytest.approx(0.004**2 + 0.01**2)
    assert cov[1, 3] == pytest.approx(-(0.01**2))
    np.linalg.cholesky(cov)


def test_calibration_layout_skips_exact_setup_values():
    setup = _setup()
    setup.sigma = {"magnet_moment": 0.0, "mag_gain": 0.0}
    assert CalibrationLayout.of(setup_sigmas(setup), "full") == CalibrationLayout(False, True, True, False)
    assert CalibrationLayout.of(setup_sigmas(setup), "none") == CalibrationLayout()
    with pytest.raises(ValueError):
        CalibrationLayout.of(setup_sigmas(setup), "everything")


@pytest.mark.parametrize("mode", ["none", "geometry", "full"])
def test_magnetometer_batch_matches_single_factors(mode):
    """The vectorised cache gives the same residuals and Jacobians as each factor on its own."""
    from factors.magnetometer import MagnetometerBatch

    rng = np.random.default_rng(7)
    setup = _setup()
    values = gtsam.Values()
    layout = CalibrationLayout.of(setup_sigmas(setup), mode)
    insert_initial(values, setup, layout)
    if layout.maps:
        for l in range(4):
            values.update(keys.mag_calibration(l), rng.normal(0, 0.004, 9))
    params = MagneticParams.from_setup(setup)
    batch = MagnetometerBatch(params, layout)
    subsets = [[0, 1, 2, 3], [2], [0, 3], [1, 2, 3]]
    singles, batched = [], []
    for k, mags in enumerate(subsets):
        _state(rng, values, k)
        if k % 2 == 0:
            values.insert(keys.earth_field(k // 2), np.array([0.4, -0.9]) + rng.normal(0, 0.01, 2))
        y = rng.normal(size=(len(mags), 3))
        noise = magnetometer_noise(np.full(len(mags), 0.01), None)
        singles.append(magnetometer_factor(k, k // 2, y, mags, params, layout, noise))
        batched.append(batch.add(k, k // 2, y, mags, noise))
    for prepared in (False, True):
        if prepared:
            batch.prepare(values, jacobians=True)
        for f_single, f_batch in zip(singles, batched):
            np.testing.assert_allclose(f_batch.unwhitenedError(values), f_single.unwhitenedError(values),
                                       rtol=1e-12, atol=1e-12)
            A1, b1 = f_single.linearize(values).jacobian()
            A2, b2 = f_batch.linearize(values).jacobian()
            np.testing.assert_allclose(A2, A1, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(b2, b1, rtol=1e-10, atol=1e-12)
    # Values other than the prepared ones are computed directly, not served from the cache.
    moved = values.retract(values.zeroVectors())
    moved.update(keys.hand_pose(0), moved.atPose3(keys.hand_pose(0)).compose(
        gtsam.Pose3(gtsam.Rot3(), np.array([0.01, 0.0, 0.0]))))
    np.testing.assert_allclose(batched[0].unwhitenedError(moved), singles[0].unwhitenedError(moved), atol=1e-12)
    batch.clear()
    _check(batched[1], values)


# --------------------------------------------------------------------------- samples between keyframes


def _prediction(rng, keyframe=0, gravity=9.81):
    """A SamplePrediction from a real preintegration of random IMU samples (3 intervals, 4 sub-steps each)."""
    from factors.relative import SamplePrediction

    out = []
    for _ in range(2):
        params = gtsam.PreintegrationParams.MakeSharedU(gravity)
        params.setAccelerometerCovariance(1e-4 * np.eye(3))
        params.setGyroscopeCovariance(1e-6 * np.eye(3))
        params.setIntegrationCovariance(1e-6 * np.eye(3))
        pim = gtsam.PreintegratedImuMeasurements(params, gtsam.imuBias.ConstantBias())
        for _ in range(12):
            pim.integrateMeasurement(rng.normal(0, 3.0, 3) + [0, 0, 9.81], rng.normal(0, 2.0, 3), 1 / 240)
        out.append((pim, (pim.deltaRij().matrix(), pim.deltaPij(), pim.deltaVij())))
    (pim_b, d_b), (pim_t, d_t) = out
    pred = SamplePrediction(keyframe=keyframe, dt=pim_b.deltaTij(), trunk=d_b, hand=d_t,
                            gravity=np.array([0.0, 0.0, -gravity]))
    return pred, pim_b, pim_t


def test_predict_state_matches_gtsam_navstate_prediction():
    from factors.relative import predict_state

    rng = np.random.default_rng(11)
    pred, pim, _ = _prediction(rng)
    R, p, v = _rand_rot(rng), rng.normal(size=3), rng.normal(size=3)
    want = pim.predict(gtsam.NavState(R, p, v), gtsam.imuBias.ConstantBias())
    R_j, p_j, v_j = predict_state(R.matrix(), p, v, pred.dt, *pred.trunk, pred.gravity)
    np.testing.assert_allclose(R_j, want.attitude().matrix(), atol=1e-12)
    np.testing.assert_allclose(p_j, want.position(), atol=1e-12)
    np.testing.assert_allclose(v_j, want.velocity(), atol=1e-12)


@pytest.mark.parametrize("mode", ["none", "full"])
def test_predicted_magnetometer_factor_jacobians(mode):
    """A sample between keyframes: Jacobians w.r.t. keyframe poses and velocities chain through the prediction."""
    from factors.relative import predicted_poses

    rng = np.random.default_rng(3 + len(mode))
    setup = _setup()
    values = gtsam.Values()
    _state(rng, values, k=6)
    values.insert(keys.trunk_vel(6), rng.normal(0, 0.5, 3))
    values.insert(keys.hand_vel(6), rng.normal(0, 0.5, 3))
    values.insert(keys.earth_field(1), np.array([0.4, -0.9]))
    layout = CalibrationLayout.of(setup_sigmas(setup), mode)
    insert_initial(values, setup, layout)
    if mode == "full":
        for l in range(4):
            values.update(keys.mag_calibration(l), rng.normal(0, 0.004, 9))
    pred = _prediction(rng, keyframe=6)[0]
    params = MagneticParams.from_setup(setup)
    mags = [0, 2, 3]
    y = rng.normal(size=(len(mags), 3))
    noise = magnetometer_noise(np.full(len(mags), 0.01), None)
    factor = magnetometer_factor(8, 1, y, mags, params, layout, noise, pred)
    assert list(factor.keys())[:5] == [keys.trunk_pose(6), keys.hand_pose(6), keys.trunk_vel(6), keys.hand_vel(6),
                                       keys.earth_field(1)]
    _check(factor, values)
    # The residual is the model at the predicted poses.
    R_gb, p_b, R_gt, p_t = predicted_poses(values, pred, keys.trunk_pose(6), keys.hand_pose(6), keys.trunk_vel(6),
                                           keys.hand_vel(6))
    rel = relative_pose(gtsam.Pose3(gtsam.Rot3(R_gb), p_b), gtsam.Pose3(gtsam.Rot3(R_gt), p_t))
    p = read_params(values, setup, layout).subset(mags)
    want = magnetometer_model(rel.p_tb, rel.R_bt, rel.R_gb, earth_field_3d(values.atVector(keys.earth_field(1))), p)
    np.testing.assert_allclose(factor.unwhitenedError(values), (want - y).ravel(), atol=1e-12)
    # The batched factor agrees (residual and Jacobians) with the single one, prepared or not.
    from factors.magnetometer import MagnetometerBatch
    batch = MagnetometerBatch(params, layout)
    _state(rng, values, k=0)
    f0 = batch.add(0, 1, rng.normal(size=(4, 3)), [0, 1, 2, 3], magnetometer_noise(np.full(4, 0.01), None))
    single0 = magnetometer_factor(0, 1, batch._y[0], [0, 1, 2, 3], params, layout,
                                  magnetometer_noise(np.full(4, 0.01), None))
    fb = batch.add(8, 1, y, mags, noise, pred)
    batch.prepare(values, jacobians=True)
    try:
        for a, b in ((fb, factor), (f0, single0)):
            A1, b1 = b.linearize(values).jacobian()
            A2, b2 = a.linearize(values).jacobian()
            np.testing.assert_allclose(A2, A1, rtol=1e-10, atol=1e-10)
            np.testing.assert_allclose(b2, b1, rtol=1e-10, atol=1e-12)
    finally:
        batch.clear()


# --------------------------------------------------------------------------- linearisation in bulk


def _same_quadratic(bulk: gtsam.GaussianFactorGraph, single: gtsam.GaussianFactorGraph, values, rng, n=4):
    """Both linear graphs give the same 0.5 |A d - b|^2 at zero and at random tangent steps d."""
    zero = values.zeroVectors()
    steps = [zero]
    for _ in range(n):
        d = gtsam.VectorValues()
        for k in values.keys():
            d.insert(k, rng.normal(0, 1e-2, zero.at(k).size))
        steps.append(d)
    for d in steps:
        assert bulk.error(d) == pytest.approx(single.error(d), rel=1e-10, abs=1e-12)


def _diagonal_of(gfg: gtsam.GaussianFactorGraph, key_dims: dict) -> dict:
    out = {}
    for i in range(gfg.size()):
        f = gfg.at(i)
        A, _ = f.jacobian()
        c = 0
        for k in f.keys():
            d = key_dims[k]
            out[k] = out.get(k, 0) + np.sum(A[:, c:c + d] ** 2, axis=0)
            c += d
    return out


def _check_diagonal(batch, single: gtsam.GaussianFactorGraph, values):
    zero = values.zeroVectors()
    dims = {k: zero.at(k).size for k in values.keys()}
    want = _diagonal_of(single, dims)
    got = {}
    for ks, squares in batch.diagonal():
        for k, sq in zip(ks.tolist(), squares):
            got[k] = got.get(k, 0) + sq
    for k in set(want) | set(got):
        np.testing.assert_allclose(got.get(k, np.zeros(dims[k])), want.get(k, np.zeros(dims[k])),
                                   rtol=1e-10, atol=1e-12)


@pytest.mark.parametrize("mode", ["none", "full"])
@pytest.mark.parametrize("huber", [None, 1.0])
def test_magnetometer_batch_linearises_like_gtsam(mode, huber):
    """Bulk linearisation = gtsam's of the single factors: same quadratic form, cost and diag(J^T J).

    Keyframes 0 and 3 with predicted samples between them and a knot change
    inside keyframe 0's samples; some magnetometers missing, one axis left out,
    readings far enough off that the Huber weights are active.
    """
    from factors.magnetometer import MagnetometerBatch

    rng = np.random.default_rng(21)
    setup = _setup()
    params = MagneticParams.from_setup(setup)
    layout = CalibrationLayout.of(setup_sigmas(setup), mode)
    values = gtsam.Values()
    insert_initial(values, setup, layout)
    if layout.maps:
        for l in range(4):
            values.update(keys.mag_calibration(l), rng.normal(0, 0.004, 9))
    for kf in (0, 3):
        _state(rng, values, kf)
        values.insert(keys.trunk_vel(kf), rng.normal(0, 0.5, 3))
        values.insert(keys.hand_vel(kf), rng.normal(0, 0.5, 3))
    for j in range(2):
        values.insert(keys.earth_field(j), np.array([0.4, -0.9]) + rng.normal(0, 0.01, 2))
    batch = MagnetometerBatch(params, layout, huber)
    factors = gtsam.NonlinearFactorGraph()
    samples = [(0, 0, None), (1, 0, 0), (2, 1, 0), (3, 1, None), (4, 1, 3)]
    for k, j, kf in samples:
        mags = [0, 1, 2, 3] if k != 2 else [1, 3]
        pred = None if kf is None else _prediction(rng, keyframe=kf)[0]
        # Readings: the model at the (predicted) state plus offsets of 0-20 sigma.
        single = magnetometer_factor(k, j, np.zeros((len(mags), 3)), mags, params, layout,
                                     magnetometer_noise(np.full(len(mags), 1.0), None), pred)
        y = -single.unwhitenedError(values).reshape(-1, 3) + rng.normal(0, 0.02, (len(mags), 3))
        axes = np.ones((len(mags), 3), dtype=bool)
        axes[0, 1] = k != 1
        noise = magnetometer_noise(np.full(len(mags), 0.005), huber, axes)
        factors.add(batch.add(k, j, y, mags, noise, pred))
    assert batch.error(values) == pytest.approx(factors.error(values), rel=1e-12)
    single = factors.linearize(values)
    bulk = batch.linearize(values)
    assert bulk.size() == 3  # (keyframe 0, knot 0), (keyframe 0, knot 1), (keyframe 3, knot 1)
    _same_quadratic(bulk, single, values, rng)
    _check_diagonal(batch, single, values)


def test_inclination_and_volume_batches_linearise_like_gtsam():
    from factors.constraints import VolumeBatch
    from factors.inertial import InclinationBatch

    rng = np.random.default_rng(5)
    values = gtsam.Values()
    volume = MeasurementVolume(center=np.zeros(3), half_size=np.full(3, 0.4))
    incl, vol = InclinationBatch(9.81), VolumeBatch(volume, 0.01)
    factors = gtsam.NonlinearFactorGraph()
    for k in range(6):
        trunk, hand = _state(rng, values, k)
        if k % 2:  # every other hand well outside the box
            values.update(keys.hand_pose(k), gtsam.Pose3(hand.rotation(), hand.translation()
                                                         + trunk.rotation().matrix() @ np.array([0.4, 0.0, -0.3])))
        values.insert(keys.trunk_bias(k), gtsam.imuBias.ConstantBias(rng.normal(0, 0.05, 3), rng.normal(0, 0.01, 3)))
        factors.add(incl.add(keys.trunk_pose(k), keys.trunk_bias(k), rng.normal(0, 1, 3) + [0, 0, 9.8], 0.05 + k / 100))
        factors.add(vol.add(keys.trunk_pose(k), keys.hand_pose(k)))
    assert incl.error(values) + vol.error(values) == pytest.approx(factors.error(values), rel=1e-12)
    assert vol.error(values) > 0
    bulk = gtsam.GaussianFactorGraph()
    bulk.push_back(incl.linearize(values))
    bulk.push_back(vol.linearize(values))
    assert bulk.size() == 6 + 3  # inside the box: no factor (zero error and Jacobian)
    single = factors.linearize(values)
    _same_quadratic(bulk, single, values, rng)

    class Both:
        def diagonal(self):
            return incl.diagonal() + vol.diagonal()

    _check_diagonal(Both(), single, values)
