"""Realistic trial simulator: the paper's three seated tasks, measured by MTw-like IMUs and magnetometers.

``simulate(SimulationOptions(condition=1, seed=0))`` returns a
:class:`fgtrack.types.Recording` with its ``reference`` filled with the truth
at the sample times (``reference.setup`` the true setup, ``reference.extra``
the true relative velocity, the four IMU biases and the earth field at the
base). The recording's ``/setup`` holds what a lab would have measured, with
errors of the sizes in ``/setup/sigma``.

Pipeline (each stage its own module):

1. :mod:`.motion` -- trunk and hand kinematics with analytic derivatives;
2. :mod:`.setup` -- true panel, magnet and earth field; the erroneous measured setup;
3. :mod:`.sensors` -- IMU readings, magnetometer readings (cylinder field,
   earth-field gradient, calibration residuals, noise, saturation) and packet loss;
4. :mod:`.faults` -- optional faults (``SimulationOptions.faults``): more packet
   loss, a gap on every unit, a low saturation limit, the hand out of the
   magnet's reach, a ferromagnetic object near one magnetometer.

Determinism: one ``np.random.default_rng(seed)`` is split with ``spawn`` into
one child generator per stage, so a seed fixes every array, and switching an
error effect off (or ``ideal=True``) leaves the motion and all other draws as
they were. Faults draw from their own child generator, so switching one on
changes nothing else a seed produces (the out-of-reach fault changes the
hand's motion inside its window only).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from fgtrack.errors import InputError
from fgtrack.rotations import quat_to_rot, rot_to_quat
from fgtrack.simulation.faults import FaultOptions, FaultStreams, disturbance_field_uT, excursion, gap_mask
from fgtrack.simulation.motion import MotionOptions, MotionTruth, simulate_motion
from fgtrack.simulation.sensors import (
    FIELD_MODELS, ImuErrorOptions, MagnetometerErrorOptions, PacketLossOptions, calibration_residuals,
    field_gradient, imu_readings, loss_mask, magnet_field_b, magnetometer_readings, scale_matrices,
)
from fgtrack.simulation.setup import LabSetup, SetupErrorOptions, measured_setup, panel_layout, true_setup
from fgtrack.types import Recording, Reference, Setup

#: The ``simulator`` file attribute.
SIMULATOR_NAME = "fgtrack.simulation"
CONDITIONS = (1, 2, 3)
MAG_UNITS = ("normalized", "uT")


@dataclass
class SimulationOptions:
    """Everything that determines a simulated trial.

    Attributes
    ----------
    condition : int
        1 static trunk / reaching hand, 2 turning trunk / still hand, 3 pick and place.
    seed : int
    duration : float, s
    rate : float, Hz
    n_mag : int
        L >= 1 magnetometers on the chest panel; magnetometer 0 is the base IMU.
    mag_unit : str
        ``"normalized"`` (earth field norm 1) or ``"uT"``.
    ideal : bool
        Turn every error effect off (see :meth:`ideal_copy`); faults stay as set.
    imu, packet_loss, magnetometer, setup_errors : option dataclasses
        One field per error effect; each has ``off()``.
    motion : MotionOptions
    lab : LabSetup
        True physical constants (panel, magnet, earth field).
    faults : FaultOptions
        Injected faults (:mod:`fgtrack.simulation.faults`), all off by default.
    lab_seed : int or None
        Seed of the lab itself: the magnetometers' mounting rotations, the setup's
        measurement errors, the magnetometers' calibration residuals and the field
        gradient. Trials with the same ``lab_seed`` and different ``seed`` are
        different movements in one unchanged lab (a calibration carried over from
        one applies to the other). None: drawn from ``seed``.
    """

    condition: int = 1
    seed: int = 0
    duration: float = 70.0
    rate: float = 60.0
    n_mag: int = 4
    mag_unit: str = "normalized"
    ideal: bool = False
    imu: ImuErrorOptions = field(default_factory=ImuErrorOptions)
    packet_loss: PacketLossOptions = field(default_factory=PacketLossOptions)
    magnetometer: MagnetometerErrorOptions = field(default_factory=MagnetometerErrorOptions)
    setup_errors: SetupErrorOptions = field(default_factory=SetupErrorOptions)
    motion: MotionOptions = field(default_factory=MotionOptions)
    lab: LabSetup = field(default_factory=LabSetup)
    faults: FaultOptions = field(default_factory=FaultOptions)
    lab_seed: int | None = None

    def ideal_copy(self) -> "SimulationOptions":
        """The same trial (motion, true setup) with every error effect off.

        Perfect IMUs, no packet loss, noise-free unsaturated magnetometers with
        exact calibration in a homogeneous earth field, the point-dipole field
        (so the readings equal :func:`fgtrack.models.magnetic.magnetometer_model`
        at the truth), and a /setup equal to the truth.

        ``faults`` are kept: they are explicit requests, not error effects, so
        an ideal trial can still have (say) a gap or a disturbance in it.
        """
        return dataclasses.replace(
            self, ideal=True, imu=ImuErrorOptions.off(), packet_loss=PacketLossOptions.off(),
            magnetometer=MagnetometerErrorOptions.off(), setup_errors=SetupErrorOptions.off(),
        )

    def validate(self) -> None:
        """Raise :class:`InputError` naming the first bad option."""
        if self.condition not in CONDITIONS:
            raise InputError(f"condition {self.condition!r}: expected 1, 2 or 3")
        if not isinstance(self.n_mag, (int, np.integer)) or self.n_mag < 1:
            raise InputError(f"magnetometers {self.n_mag!r}: expected at least 1")
        if not np.isfinite(self.duration) or self.duration <= 0:
            raise InputError(f"duration {self.duration!r}: expected a positive number of seconds")
        if not np.isfinite(self.rate) or self.rate <= 0:
            raise InputError(f"rate {self.rate!r}: expected a positive sample rate in Hz")
        if int(round(self.duration * self.rate)) < 2:
            raise InputError(f"duration {self.duration!r} s at {self.rate:g} Hz: fewer than 2 samples")
        if self.mag_unit not in MAG_UNITS:
            raise InputError(f"unit {self.mag_unit!r}: expected 'normalized' or 'uT'")
        if self.magnetometer.field_model not in FIELD_MODELS:
            raise InputError(f"field model {self.magnetometer.field_model!r}: expected 'cylinder' or 'dipole'")
        loss = self.packet_loss
        if not 0.0 <= loss.rate < 0.5 or not 1 <= loss.burst_min <= loss.burst_max:
            raise InputError(f"packet loss rate {loss.rate!r}, bursts {loss.burst_min}-{loss.burst_max}: "
                             "expected 0 <= rate < 0.5 and 1 <= burst_min <= burst_max")
        try:
            seed_ok = int(self.seed) == self.seed and self.seed >= 0
        except (TypeError, ValueError):
            seed_ok = False
        if not seed_ok:
            raise InputError(f"seed {self.seed!r}: expected a non-negative integer")
        if self.lab_seed is not None and not (isinstance(self.lab_seed, (int, np.integer)) and self.lab_seed >= 0):
            raise InputError(f"lab_seed {self.lab_seed!r}: expected a non-negative integer or None")
        self.faults.validate(float(self.duration), int(self.n_mag))


# --------------------------------------------------------------------------- stages


@dataclass
class _Streams:
    """One child generator per independent source of randomness."""

    motion: np.random.Generator
    mag_build: np.random.Generator
    setup_errors: np.random.Generator
    imu: np.random.Generator
    mag_calibration: np.random.Generator
    mag_noise: np.random.Generator
    gradient: np.random.Generator
    loss: np.random.Generator
    # Spawned last: adding them left the children above (and so every earlier seed's data) unchanged.
    faults: np.random.Generator
    imu_scale: np.random.Generator

    @classmethod
    def from_seed(cls, seed: int) -> "_Streams":
        children = np.random.default_rng(seed).spawn(len(dataclasses.fields(cls)))
        return cls(*children)


def _unit_factor(options: SimulationOptions) -> float:
    """Multiplier from uT to the unit of /mag."""
    return 1.0 if options.mag_unit == "uT" else 1.0 / options.lab.earth_field_uT


def _imu_data(truth: MotionTruth, opts: ImuErrorOptions, rate: float, rng: np.random.Generator,
              scale_rng: np.random.Generator) -> dict:
    """The four IMU arrays and their true biases."""
    o = opts.effective()
    sg, sa = o.noise_sigma(rate)
    dt = 1.0 / rate
    S = scale_matrices(o.scale_sigma, o.cross_axis_sigma, 4, scale_rng)
    out = {}
    # Fixed order of draws (and of S): base gyro, base acc, target gyro, target acc.
    for i, (unit, w, f) in enumerate((("base", truth.w_b, truth.f_b), ("target", truth.w_t, truth.f_t))):
        out[f"{unit}_gyr"], out[f"{unit}_gyr_bias"] = imu_readings(w @ S[2 * i].T, sg, o.gyr_bias_sigma,
                                                                   o.gyr_bias_walk, dt, rng)
        out[f"{unit}_acc"], out[f"{unit}_acc_bias"] = imu_readings(f @ S[2 * i + 1].T, sa, o.acc_bias_sigma,
                                                                   o.acc_bias_walk, dt, rng)
    return out


def _earth_field_at(truth: MotionTruth, setup: Setup, lab: LabSetup, gradient: np.ndarray) -> np.ndarray:
    """Earth field in frame g at each magnetometer, (N, L, 3) uT.

    ``B_g(p) = B_0 + G (p - p_0)`` with p_0 the base's starting position, so the
    base sees exactly ``B_0`` at t = 0 and a slowly drifting field as the trunk moves.
    """
    p_l = truth.p_b[:, None, :] + np.einsum("nij,lj->nli", truth.R_gb, setup.mag_position)
    return lab.earth_field_g() + np.einsum("ij,nlj->nli", gradient, p_l - truth.p_b[0])


def _mag_data(truth: MotionTruth, setup: Setup, options: SimulationOptions, streams: _Streams,
              fault_rng: FaultStreams):
    """Magnetometer readings (N, L, 3) in the unit of /mag, the earth field at the base (N, 3),
    the calibration maps (L, 3, 3) and the disturbance field (N, L, 3, frame b, unit of /mag) or None."""
    o = options.magnetometer.effective()
    lab = options.lab
    k = _unit_factor(options)
    A = calibration_residuals(setup.n_mag, o, streams.mag_calibration)
    G = field_gradient(o, streams.gradient)
    B_g = _earth_field_at(truth, setup, lab, G)                                   # (N, L, 3) uT
    earth_b = np.einsum("nji,nlj->nli", truth.R_gb, B_g)                          # R_gb^T B_g
    total = earth_b
    if setup.has_magnet:
        R_tm = quat_to_rot(setup.magnet_orientation)
        R_bm = truth.R_bt @ R_tm
        p_mb = truth.p_tb + truth.R_bt @ setup.magnet_position
        total = total + magnet_field_b(setup.mag_position, p_mb, R_bm, setup.magnet_moment, o.field_model,
                                       lab.magnet_diameter, lab.magnet_height, lab.magnet_polarization)
    disturbance = None
    faults = options.faults
    if faults.disturbance is not None:
        index = int(faults.disturbance[0])
        disturbance = np.zeros_like(total)
        disturbance[:, index] = disturbance_field_uT(truth.time, earth_b[:, index], lab.earth_field_uT, faults,
                                                     fault_rng.disturbance)
        total = total + disturbance
        disturbance = k * disturbance
    z = k * total
    mag_range = setup.mag_range
    y = magnetometer_readings(z, quat_to_rot(setup.mag_orientation), A, k * o.noise_uT, mag_range, streams.mag_noise)
    # The earth field "at the base" is the field at magnetometer 0 (the base IMU, origin of b).
    return y, k * B_g[:, 0, :], A, disturbance


def _apply_packet_loss(arrays: dict, mag: np.ndarray, opts: PacketLossOptions, rng: np.random.Generator,
                       gap: np.ndarray | None = None) -> dict:
    """NaN rows where a unit lost a sample: base IMU with magnetometer 0, hand IMU, magnetometers 1..L-1.

    ``gap`` (N,) bool: samples every unit lost (the gap fault), on top of the packet loss.
    Without target arrays (trunk-only) the hand's losses are drawn all the same,
    so the base unit loses the same samples as in the full trial.
    """
    n, L = mag.shape[:2]
    gap = np.zeros(n, dtype=bool) if gap is None else gap
    base = loss_mask(n, opts, rng) | gap
    target = loss_mask(n, opts, rng) | gap
    mags = [base] + [loss_mask(n, opts, rng) | gap for _ in range(1, L)]
    arrays = dict(arrays)
    for name in ("base_acc", "base_gyr"):
        arrays[name] = np.where(base[:, None], np.nan, arrays[name])
    for name in ("target_acc", "target_gyr"):
        if name in arrays:
            arrays[name] = np.where(target[:, None], np.nan, arrays[name])
    lost = np.stack(mags, axis=1)                                                 # (N, L)
    arrays["mag"] = np.where(lost[:, :, None], np.nan, mag)
    return arrays


def _min_magnet_distance(truth: MotionTruth, setup: Setup) -> float:
    p_mb = truth.p_tb + truth.R_bt @ setup.magnet_position
    return float(np.min(np.linalg.norm(p_mb[:, None, :] - setup.mag_position[None], axis=-1)))


#: The hand must not pass through the panel: closest allowed magnet-magnetometer distance [m].
MIN_MAGNET_DISTANCE = 0.04


def simulate(options: SimulationOptions) -> Recording:
    """Simulate one trial.

    Parameters
    ----------
    options : SimulationOptions

    Returns
    -------
    Recording
        ``time`` (N,) = k / rate; IMU arrays (N, 3); ``mag`` (N, L, 3) in
        ``options.mag_unit``; ``setup`` the measured setup (with ``sigma``);
        ``reference`` the truth at every sample: ``p_tb``, ``q_bt``, ``q_gb``,
        ``setup`` (true), and ``extra`` with ``v_tb`` (N, 3) m/s, the biases
        ``base_gyr_bias``, ``target_gyr_bias`` (rad/s), ``base_acc_bias``,
        ``target_acc_bias`` (m/s^2), each (N, 3), ``earth_field`` (N, 3) B_g at
        the base in the unit of /mag, and ``mag_calibration`` (L, 3, 3), the
        true residual calibration maps A_l; with the disturbance fault also
        ``mag_disturbance`` (N, L, 3), the object's field at each magnetometer
        in frame b, unit of /mag (zero except at the disturbed one).
        ``attrs``: ``condition``, ``seed``, ``simulator``, ``simulator_version``,
        ``ideal``, ``field_model``, and one ``fault_*`` entry per applied fault
        (:meth:`FaultOptions.attrs`).

    Raises
    ------
    InputError
        For invalid options.
    """
    return _simulate(options, trunk_only=False)


def simulate_trunk_only(options: SimulationOptions) -> Recording:
    """Simulate the base unit of a trial alone: its IMU and magnetometers, no hand unit, no magnet.

    The trunk's motion, the base IMU's errors, the magnetometers' calibration
    residuals, noise and packet loss are those of :func:`simulate` for the same
    options; the magnetometers read the earth field (and an injected
    disturbance) without the magnet's field. Any ``options.rate`` works (e.g.
    2000/7 Hz, the rate of a 9-axis IMU); ``options.n_mag = 1`` is a 9-axis
    IMU (magnetometer 0 at the origin of frame b).

    Returns
    -------
    Recording
        A trunk-only recording (``rec.trunk_only``): ``target_acc =
        target_gyr = None``, no magnet in ``setup`` (nor its sigmas), and the
        truth in ``reference``: ``q_gb``, ``setup`` (true), ``extra`` with
        ``base_gyr_bias``, ``base_acc_bias``, ``earth_field`` and
        ``mag_calibration`` (as in :func:`simulate`, and ``mag_disturbance``
        with the disturbance fault). ``attrs`` as in :func:`simulate`.

    Raises
    ------
    InputError
        For invalid options, and for the out-of-reach fault (it moves the hand).
    """
    if options.faults.out_of_reach is not None:
        raise InputError("out-of-reach fault: moves the hand, which a trunk-only simulation does not have")
    return _simulate(options, trunk_only=True)


def _without_magnet(setup: Setup) -> Setup:
    sigma = {k: v for k, v in setup.sigma.items() if not k.startswith("magnet_")}
    return dataclasses.replace(setup, magnet_position=None, magnet_moment=None, magnet_orientation=None, sigma=sigma)


def _simulate(options: SimulationOptions, trunk_only: bool) -> Recording:
    options.validate()
    if options.ideal:
        options = options.ideal_copy()
    from fgtrack import __version__

    streams = _Streams.from_seed(int(options.seed))
    if options.lab_seed is not None:
        lab_streams = _Streams.from_seed(int(options.lab_seed))
        streams = dataclasses.replace(streams, mag_build=lab_streams.mag_build, setup_errors=lab_streams.setup_errors,
                                      mag_calibration=lab_streams.mag_calibration, gradient=lab_streams.gradient)
    fault_rng = FaultStreams.from_generator(streams.faults)
    faults = options.faults
    lab = options.lab
    n = int(round(options.duration * options.rate))
    time = np.arange(n) / options.rate
    away = None
    if faults.out_of_reach is not None:
        # The panel's positions are fixed by the layout (only its small rotations are drawn).
        away = excursion(time, panel_layout(options.n_mag, lab.panel_width, lab.panel_height),
                         float(np.linalg.norm(lab.magnet_position)), faults, fault_rng.out_of_reach)
    truth = simulate_motion(options.condition, time, options.motion, streams.motion, gravity=lab.gravity,
                            excursion=away)

    mag_opts = options.magnetometer.effective()
    k = _unit_factor(options)
    range_uT = mag_opts.range_uT if faults.mag_range is None else float(faults.mag_range)
    mag_range = None if range_uT is None else k * range_uT
    setup_true = true_setup(options.n_mag, lab, options.mag_unit, streams.mag_build, mag_range)
    if not trunk_only and _min_magnet_distance(truth, setup_true) < MIN_MAGNET_DISTANCE:
        raise InputError(f"motion options put the magnet closer than {MIN_MAGNET_DISTANCE} m to a magnetometer")
    setup_file = measured_setup(setup_true, options.setup_errors, streams.setup_errors, mag_opts.gain_sigma)
    if trunk_only:  # after the draws of the full trial, so that everything else stays as it is there
        setup_true, setup_file = _without_magnet(setup_true), _without_magnet(setup_file)

    imu = _imu_data(truth, options.imu, options.rate, streams.imu, streams.imu_scale)
    mag, earth_field, A, disturbance = _mag_data(truth, setup_true, options, streams, fault_rng)
    loss = options.packet_loss
    if faults.packet_loss is not None:
        loss = dataclasses.replace(loss, enabled=True, rate=float(faults.packet_loss))
    units = ("base_acc", "base_gyr") if trunk_only else ("base_acc", "base_gyr", "target_acc", "target_gyr")
    data = _apply_packet_loss({key: imu[key] for key in units}, mag, loss, streams.loss, gap_mask(time, faults.gap))

    reference = Reference(
        time=time, p_tb=truth.p_tb, q_bt=rot_to_quat(truth.R_bt), q_gb=rot_to_quat(truth.R_gb),
        setup=setup_true,
        extra={
            "v_tb": truth.v_tb,
            "base_gyr_bias": imu["base_gyr_bias"], "target_gyr_bias": imu["target_gyr_bias"],
            "base_acc_bias": imu["base_acc_bias"], "target_acc_bias": imu["target_acc_bias"],
            "earth_field": earth_field,
            "mag_calibration": A,
        },
    )
    if disturbance is not None:
        reference.extra["mag_disturbance"] = disturbance
    if trunk_only:
        reference.p_tb = reference.q_bt = None
        for key in ("v_tb", "target_gyr_bias", "target_acc_bias"):
            del reference.extra[key]
        data.update(target_acc=None, target_gyr=None)
    attrs = {
        "condition": int(options.condition), "seed": int(options.seed),
        **({} if options.lab_seed is None else {"lab_seed": int(options.lab_seed)}), "simulator": SIMULATOR_NAME,
        "simulator_version": __version__, "ideal": bool(options.ideal), "field_model": mag_opts.field_model,
        **faults.attrs(),
    }
    return Recording(time=time, setup=setup_file, reference=reference, attrs=attrs, **data)


__all__ = [
    "FaultOptions", "ImuErrorOptions", "LabSetup", "MagnetometerErrorOptions", "MotionOptions", "PacketLossOptions",
    "SetupErrorOptions", "SimulationOptions", "simulate", "simulate_trunk_only",
]
