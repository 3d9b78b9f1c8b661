"""Sensor faults and magnetic disturbances the simulator can add to a trial (issue #6).

Every fault is one field of :class:`FaultOptions` (the ``faults`` field of
:class:`fgtrack.simulation.SimulationOptions`) and is off when that field is
None. Faults are explicit requests, so they stay on in ideal mode
(``SimulationOptions(ideal=True)`` or :meth:`~fgtrack.simulation.SimulationOptions.ideal_copy`):
an ideal trial with a gap is the ideal trial with NaN rows in it.

=====================  =====================================================================
field                  effect
=====================  =====================================================================
``packet_loss``        rate (0 <= rate < 0.5; the robustness claim is for <= 0.10) replacing
                       ``SimulationOptions.packet_loss.rate``; the existing burst model
                       and its random stream are reused, so a higher rate loses a
                       superset of the samples a lower one loses
``gap``                ``(start_s, duration_s)``: every unit (both IMUs, all
                       magnetometers) reads NaN for ``start <= t < start + duration``
``mag_range``          saturation limit [uT] replacing the magnetometers' ``range_uT``:
                       components clip at +-limit and ``/setup/mag_range`` holds it (in
                       the unit of /mag). Below the earth field's vertical component
                       (about 45 uT) an axis is saturated almost always.
``out_of_reach``       ``(start_s, duration_s)``: the hand leaves on a minimum-jerk move
                       to a pose ``reach_distance`` or more from every magnetometer (arm
                       stretched out forward and to the right, inside the box of
                       half-size ``reach_volume`` around the panel that an arm cannot
                       leave), holds it with a slow wobble, and
                       comes back so that it is on its planned path again at
                       ``start + duration``; each move takes ``reach_transition``. Done in
                       :mod:`.motion` (:class:`~.motion.Excursion`), so IMUs,
                       magnetometers and reference agree
``disturbance``        ``(magnetometer_index, start_s, duration_s)``: a steel object fixed
                       to the trunk ``disturbance_distance`` from that magnetometer; its
                       dipole (induced by the earth field, so it changes as the trunk
                       turns, plus a remanent part) adds to that magnetometer's field
                       only, ramped in and out over ``disturbance_ramp`` (minimum jerk)
=====================  =====================================================================

Every window must lie inside the trial: ``start > 0`` and ``start + duration <= duration``
of the trial (the first sample always exists: a recording starts once every unit
streams). Randomness (the out-of-reach pose and wobble, the object's direction and
remanence) comes from the simulator's own ``faults`` child generator, split once
more per fault, so switching faults on or off never changes any other draw of a
seed. The applied faults are written to the recording's attributes
(:meth:`FaultOptions.attrs`, e.g. ``fault_gap = "30.0:2.0"``) and the true
disturbance field to ``/reference/mag_disturbance``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from fgtrack.errors import InputError
from fgtrack.simulation.motion import Excursion, MinJerkWindow, random_sway
from fgtrack.simulation.sensors import dipole_field_uT

#: Largest packet-loss rate the option accepts (the loss model's own limit).
MAX_PACKET_LOSS = 0.5


@dataclass
class FaultOptions:
    """Faults to inject into a simulated trial; all off (None) by default.

    Attributes
    ----------
    packet_loss : float or None
        Share of lost samples per unit, replacing the normal packet-loss rate.
    gap : (start_s, duration_s) or None
        Every unit missing for this period.
    mag_range : float or None, uT
        Magnetometer saturation limit.
    out_of_reach : (start_s, duration_s) or None
        The hand far from the panel for this period (moves included).
    disturbance : (magnetometer_index, start_s, duration_s) or None
        A ferromagnetic object near one magnetometer for this period (ramps included).
    reach_distance : float, m
        Smallest distance between the magnet and any magnetometer while away
        (0.8 m: the magnet's field is then at most ~0.3 uT, about the noise).
    reach_volume : float, m
        The held hand stays inside the axis-aligned box of this half-size
        around the magnetometers' centroid: the estimators' default measurement
        volume (:meth:`fgtrack.models.constraints.MeasurementVolume.around`),
        which no arm can leave.
    reach_transition : float, s
        Duration of the move out and of the move back.
    reach_wobble : float, m
        Amplitude of the hand's slow wobble while held away.
    disturbance_distance : float, m
        Distance of the object's centre from the magnetometer.
    disturbance_induced_uT : float, uT
        Field of the induced dipole at the magnetometer when the earth field
        points along the line between them (the largest induced field).
    disturbance_remanent_uT : float, uT
        Field of the remanent dipole at the magnetometer.
    disturbance_ramp : float, s
        Duration of the ramp in and of the ramp out.
    """

    packet_loss: float | None = None
    gap: tuple | None = None
    mag_range: float | None = None
    out_of_reach: tuple | None = None
    disturbance: tuple | None = None
    reach_distance: float = 0.8
    reach_volume: float = 0.8
    reach_transition: float = 1.0
    reach_wobble: float = 0.01
    disturbance_distance: float = 0.04
    disturbance_induced_uT: float = 15.0
    disturbance_remanent_uT: float = 8.0
    disturbance_ramp: float = 0.5

    @property
    def active(self) -> bool:
        """True when any fault is requested."""
        return any(v is not None for v in (self.packet_loss, self.gap, self.mag_range, self.out_of_reach,
                                           self.disturbance))

    def validate(self, duration: float, n_mag: int) -> None:
        """Raise :class:`InputError` naming the first bad fault option.

        Parameters
        ----------
        duration : float, s
            Length of the trial.
        n_mag : int
            Number of magnetometers L.
        """
        if self.packet_loss is not None:
            r = _number(self.packet_loss, "packet loss rate")
            if not 0.0 <= r < MAX_PACKET_LOSS:
                raise InputError(f"packet loss rate {self.packet_loss!r}: expected 0 <= rate < {MAX_PACKET_LOSS}")
        if self.gap is not None:
            _window("gap", self.gap, duration)
        if self.mag_range is not None:
            r = _number(self.mag_range, "mag range")
            if not r > 0.0:
                raise InputError(f"mag range {self.mag_range!r}: expected a positive limit in uT")
        for name, value in (("reach distance", self.reach_distance), ("reach transition", self.reach_transition),
                            ("reach volume", self.reach_volume),
                            ("disturbance distance", self.disturbance_distance),
                            ("disturbance ramp", self.disturbance_ramp)):
            if not _number(value, name) > 0.0:
                raise InputError(f"{name} {value!r}: expected a positive number")
        for name, value in (("reach wobble", self.reach_wobble),
                            ("disturbance induced field", self.disturbance_induced_uT),
                            ("disturbance remanent field", self.disturbance_remanent_uT)):
            if not _number(value, name) >= 0.0:
                raise InputError(f"{name} {value!r}: expected a non-negative number")
        if self.out_of_reach is not None:
            start, length = _window("out of reach", self.out_of_reach, duration)
            if length < 2.0 * self.reach_transition:
                raise InputError(f"out of reach {_fmt_window(self.out_of_reach)}: duration shorter than the moves "
                                 f"out and back ({2.0 * self.reach_transition:g} s)")
        if self.disturbance is not None:
            d = self.disturbance
            if not isinstance(d, (tuple, list)) or len(d) != 3:
                raise InputError(f"disturbance {d!r}: expected (magnetometer, start_s, duration_s)")
            index = d[0]
            if isinstance(index, (bool, np.bool_)) or not isinstance(index, (int, np.integer)):
                raise InputError(f"disturbance magnetometer {index!r}: expected an integer index")
            if not 0 <= index < n_mag:
                raise InputError(f"disturbance magnetometer {index}: expected 0..{n_mag - 1} (L = {n_mag})")
            start, length = _window("disturbance", tuple(d[1:]), duration)
            if length < 2.0 * self.disturbance_ramp:
                raise InputError(f"disturbance {_fmt_window(d[1:])}: duration shorter than the ramps in and "
                                 f"out ({2.0 * self.disturbance_ramp:g} s)")

    def attrs(self) -> dict:
        """Recording attributes describing the applied faults (strings, e.g. ``fault_gap="30.0:2.0"``)."""
        out = {}
        if self.packet_loss is not None:
            out["fault_packet_loss"] = repr(float(self.packet_loss))
        if self.gap is not None:
            out["fault_gap"] = _fmt_window(self.gap)
        if self.mag_range is not None:
            out["fault_mag_range_uT"] = repr(float(self.mag_range))
        if self.out_of_reach is not None:
            out["fault_out_of_reach"] = _fmt_window(self.out_of_reach)
        if self.disturbance is not None:
            out["fault_disturbance"] = f"{int(self.disturbance[0])}:{_fmt_window(self.disturbance[1:])}"
        return out


def _number(value, name: str) -> float:
    try:
        x = float(value)
    except (TypeError, ValueError):
        raise InputError(f"{name} {value!r}: expected a number") from None
    if not np.isfinite(x):
        raise InputError(f"{name} {value!r}: expected a finite number")
    return x


def _fmt_window(window) -> str:
    return ":".join(repr(float(v)) for v in window)


def _window(name: str, window, duration: float) -> tuple[float, float]:
    """Check ``(start_s, duration_s)`` lies inside a trial of ``duration`` s; return it as floats."""
    if not isinstance(window, (tuple, list)) or len(window) != 2:
        raise InputError(f"{name} {window!r}: expected (start_s, duration_s)")
    start, length = _number(window[0], f"{name} start"), _number(window[1], f"{name} duration")
    if length <= 0.0:
        raise InputError(f"{name} {_fmt_window(window)}: expected a positive duration")
    if start <= 0.0 or start + length > duration + 1e-9:
        raise InputError(f"{name} {_fmt_window(window)}: window {start:g}-{start + length:g} s outside the "
                         f"trial (0-{duration:g} s; it must start after 0)")
    return start, length


# --------------------------------------------------------------------------- generators


@dataclass
class FaultStreams:
    """One child generator per fault that draws random numbers."""

    out_of_reach: np.random.Generator
    disturbance: np.random.Generator

    @classmethod
    def from_generator(cls, rng: np.random.Generator) -> "FaultStreams":
        return cls(*rng.spawn(2))


# --------------------------------------------------------------------------- packet loss and gaps


def gap_mask(time: np.ndarray, gap) -> np.ndarray:
    """Samples inside a gap window: ``start <= t < start + duration``, (N,) bool (all False for None)."""
    time = np.asarray(time, dtype=float)
    if gap is None:
        return np.zeros(time.shape, dtype=bool)
    start, length = float(gap[0]), float(gap[1])
    return (time >= start) & (time < start + length)


# --------------------------------------------------------------------------- out of reach


def _far_distance(u: np.ndarray, points: np.ndarray, distance: float) -> float:
    """Smallest d with ``|d u - p| >= distance`` for every row p of ``points`` (u a unit vector).

    ``|d u - p|^2 = d^2 - 2 d (u.p) + |p|^2 >= D^2`` holds for
    ``d >= u.p + sqrt(D^2 - |p|^2 + (u.p)^2)`` (D > |p|: the panel is small).
    """
    up = points @ u
    disc = distance**2 - np.sum(points * points, axis=1) + up**2
    return float(np.max(up + np.sqrt(np.maximum(disc, 0.0))))


#: Attempts at drawing a held pose that satisfies both the distance and the volume.
_FAR_POSE_TRIES = 200


def far_pose(mag_position: np.ndarray, magnet_offset: float, options: FaultOptions,
             rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Where the hand is held while out of reach: position (frame b) and hand angles.

    The arm is stretched out forward and to the right (azimuth 15-75 deg from
    straight ahead, elevation -25 to +20 deg) just far enough that the magnet,
    which is ``magnet_offset`` from the hand IMU, stays ``reach_distance`` from
    every magnetometer even with the wobble; directions whose pose would leave
    the ``reach_volume`` box are drawn again. The fingers point roughly along the arm.

    Returns
    -------
    position : (3,) array, m
    angles : (3,) array, rad
        Hand yaw, pitch, roll about the reference pose (see :mod:`.motion`).

    Raises
    ------
    InputError
        If no direction satisfies both (``reach_distance`` too large for ``reach_volume``).
    """
    mag_position = np.asarray(mag_position, dtype=float)
    centre = mag_position.mean(axis=0)
    margin = magnet_offset + options.reach_wobble + 0.005
    for _ in range(_FAR_POSE_TRIES):
        az = np.deg2rad(rng.uniform(15.0, 75.0))
        el = np.deg2rad(rng.uniform(-25.0, 20.0))
        jitter = np.deg2rad(rng.uniform(-10.0, 10.0, size=3))
        u = np.array([np.sin(el), np.cos(el) * np.sin(az), np.cos(el) * np.cos(az)])
        p = u * _far_distance(u, mag_position, options.reach_distance + margin)
        if np.all(np.abs(p - centre) <= options.reach_volume - options.reach_wobble - 0.02):
            return p, np.array([-0.7 * az, -0.5 * el, 0.0]) + jitter
    raise InputError(f"reach distance {options.reach_distance:g} m: no hand pose that far from every "
                     f"magnetometer lies within the {options.reach_volume:g} m reach volume")


def excursion(time: np.ndarray, mag_position: np.ndarray, magnet_offset: float, options: FaultOptions,
              rng: np.random.Generator) -> Excursion:
    """The out-of-reach excursion of :attr:`FaultOptions.out_of_reach` for :func:`.motion.simulate_motion`."""
    time = np.asarray(time, dtype=float)
    position, angles = far_pose(mag_position, magnet_offset, options, rng)
    wobble = random_sway(time, rng, options.reach_wobble, (0.1, 0.6), dim=3)
    start, length = (float(v) for v in options.out_of_reach)
    window = MinJerkWindow(start, length, options.reach_transition)
    return Excursion(window=window, position=position, angles=angles, wobble=wobble)


# --------------------------------------------------------------------------- disturbance


def disturbance_field_uT(time: np.ndarray, earth_b: np.ndarray, earth_field_uT: float, options: FaultOptions,
                         rng: np.random.Generator) -> np.ndarray:
    """Field of a steel object near one magnetometer, at that magnetometer, frame b, (N, 3) uT.

    The object sits at ``disturbance_distance`` from the magnetometer in a
    random direction, fixed to the trunk (a key or a phone in a pocket). Its
    moment is ``alpha B(t) + m_r``: induced by the earth field at the
    magnetometer ``B`` (frame b, so it turns with the trunk; the magnet's own
    field at the object is neglected) and a remanent part ``m_r`` of random
    direction. ``alpha`` makes the induced field ``disturbance_induced_uT`` when
    ``B`` lies along the line to the object; ``|m_r|`` makes the remanent field
    ``disturbance_remanent_uT``. The total is scaled by a minimum-jerk ramp
    from 0 to 1 and back over the disturbance window.

    Parameters
    ----------
    time : (N,) array, s
    earth_b : (N, 3) array, uT
        Earth field at the disturbed magnetometer, frame b.
    earth_field_uT : float
        Norm of the earth field.
    options : FaultOptions
        With ``disturbance`` set.
    rng : np.random.Generator

    Returns
    -------
    (N, 3) array, uT
    """
    u_obj = rng.normal(size=3)
    u_obj /= np.linalg.norm(u_obj)
    u_rem = rng.normal(size=3)
    u_rem /= np.linalg.norm(u_rem)
    r = options.disturbance_distance
    offset = -r * u_obj                                              # object -> magnetometer
    # Axial dipole field 0.1 * 2 |m| / r^3 uT: the induced moment per uT of earth field.
    alpha = options.disturbance_induced_uT * r**3 / (0.2 * earth_field_uT)
    m_rem = u_rem * options.disturbance_remanent_uT / np.linalg.norm(dipole_field_uT(offset, u_rem))
    moment = alpha * np.asarray(earth_b, dtype=float) + m_rem        # (N, 3) A m^2
    field = dipole_field_uT(np.broadcast_to(offset, moment.shape), moment)
    _, start, length = options.disturbance
    w = MinJerkWindow(float(start), float(length), options.disturbance_ramp).weight(np.asarray(time, float))
    return w.x[:, None] * field


__all__ = ["FaultOptions", "FaultStreams", "disturbance_field_uT", "excursion", "far_pose", "gap_mask"]
