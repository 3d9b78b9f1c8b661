"""Human motion of the three trial conditions, as smooth functions with analytic derivatives.

Every trajectory is built from pieces whose first two time derivatives are
known in closed form (minimum-jerk segments and sums of sinusoids), so the IMU readings derived from them are exact rather than
numerically differentiated:

- the trunk (frame b) turns and leans about a pivot in the seat; its global
  orientation is ``R_gb = Rz(yaw) Ry(lean) Rx(roll) R_hb`` and the base IMU on
  the sternum sits at a fixed offset from the pivot, so it also translates;
- the hand (frame t) moves relative to the trunk: ``p_tb(t)`` in frame b and
  ``R_bt = R_bt0 Rz(yaw) Ry(pitch) Rx(roll)`` about a palm-down pose.

Frame conventions follow the paper's Fig. 1: the base axes are x up (cranial),
y to the subject's right, z forward (anterior); the panel lies in the b x-y
plane with magnetometer 0 (the base IMU) at its top-right corner. The hand IMU
lies on the back of the hand with t_x along the fingers and t_z normal to the
back of the hand, so in the reference pose t_x = z_b, t_z = x_b.

Conditions (paper section II-D):

1. static trunk (sway of a few mm and < 2 deg), hand reaching cyclically to
   targets 0.4-0.7 m away and returning near the chest;
2. trunk turning about its long axis (+-30-45 deg, peak rate ~1.5 rad/s), hand
   held still relative to the trunk with a small tremor;
3. pick and place: trunk turning and leaning towards spots on the desk while
   the hand moves between them, mostly within 0.3 m of the panel.

The out-of-reach fault (:mod:`.faults`) adds an :class:`Excursion`: the
hand's planned curves are blended towards a held pose far from the panel and
back with a minimum-jerk weight (:func:`blend`), so its derivatives, and with
them the IMU readings, stay exact.

All randomness comes from the ``np.random.Generator`` passed in.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from fgtrack.types import GRAVITY

# --------------------------------------------------------------------------- smooth curves


@dataclass(frozen=True)
class Curve:
    """A sampled smooth function of time and its first two derivatives.

    Attributes
    ----------
    x, d1, d2 : (N,) or (N, D) arrays
        Value, first and second time derivative (unit of x per s, per s^2).
    """

    x: np.ndarray
    d1: np.ndarray
    d2: np.ndarray

    def __add__(self, other: "Curve") -> "Curve":
        return Curve(self.x + other.x, self.d1 + other.d1, self.d2 + other.d2)

    def scaled(self, c) -> "Curve":
        """The curve times a constant (scalar or broadcastable array)."""
        return Curve(c * self.x, c * self.d1, c * self.d2)

    def column(self, i: int) -> "Curve":
        """Component ``i`` of a vector curve, as a scalar curve."""
        return Curve(self.x[:, i], self.d1[:, i], self.d2[:, i])


def constant(t: np.ndarray, value) -> Curve:
    """A constant curve: value (scalar or (D,)) at every time of ``t`` (N,)."""
    value = np.asarray(value, dtype=float)
    x = np.broadcast_to(value, t.shape + value.shape).copy()
    return Curve(x, np.zeros_like(x), np.zeros_like(x))


def _min_jerk_shape(s: np.ndarray):
    """Minimum-jerk blend 10s^3 - 15s^4 + 6s^5 on s in [0, 1] and its derivatives in s."""
    s2 = s * s
    h = s2 * s * (10.0 - 15.0 * s + 6.0 * s2)
    h1 = 30.0 * s2 * (1.0 - s) ** 2
    h2 = 60.0 * s - 180.0 * s2 + 120.0 * s2 * s
    return h, h1, h2


#: Peak speed of a minimum-jerk segment is this factor times distance / duration.
MIN_JERK_PEAK = 1.875


def min_jerk_path(t: np.ndarray, knot_times, knot_values) -> Curve:
    """Piecewise minimum-jerk motion through waypoints, at rest at every waypoint.

    Between knot ``i`` and ``i + 1`` the value moves from ``knot_values[i]`` to
    ``knot_values[i + 1]`` along a minimum-jerk profile (zero velocity and
    acceleration at both ends, so the pieces join with continuous acceleration).
    Equal successive values make a dwell. Before the first knot and after the
    last the value is held.

    Parameters
    ----------
    t : (N,) array, s
    knot_times : (K,) array, s, strictly increasing
    knot_values : (K,) or (K, D) array

    Returns
    -------
    Curve with x of shape (N,) or (N, D)
    """
    kt = np.asarray(knot_times, dtype=float)
    kv = np.asarray(knot_values, dtype=float)
    vector = kv.ndim == 2
    if not vector:
        kv = kv[:, None]
    seg = np.clip(np.searchsorted(kt, t, side="right") - 1, 0, len(kt) - 2)
    T = kt[seg + 1] - kt[seg]
    s = np.clip((t - kt[seg]) / T, 0.0, 1.0)
    h, h1, h2 = _min_jerk_shape(s)
    # Outside the knot range the clipped s gives h1 = h2 = 0 and the end value.
    delta = kv[seg + 1] - kv[seg]
    x = kv[seg] + h[:, None] * delta
    d1 = (h1 / T)[:, None] * delta
    d2 = (h2 / T**2)[:, None] * delta
    if not vector:
        x, d1, d2 = x[:, 0], d1[:, 0], d2[:, 0]
    return Curve(x, d1, d2)


def blend(a: Curve, b: Curve, w: Curve) -> Curve:
    """``a + w (b - a)`` with its derivatives by the product rule.

    Parameters
    ----------
    a, b : Curve
        Scalar (N,) or vector (N, D) curves of the same shape.
    w : Curve
        Scalar weight curve (N,): 0 gives ``a``, 1 gives ``b``.
    """
    dx, d1, d2 = b.x - a.x, b.d1 - a.d1, b.d2 - a.d2
    if a.x.ndim == 2:
        wx, w1, w2 = w.x[:, None], w.d1[:, None], w.d2[:, None]
    else:
        wx, w1, w2 = w.x, w.d1, w.d2
    return Curve(a.x + wx * dx, a.d1 + w1 * dx + wx * d1, a.d2 + w2 * dx + 2.0 * w1 * d1 + wx * d2)


@dataclass(frozen=True)
class MinJerkWindow:
    """A window ``[start, start + duration]`` entered and left along minimum-jerk ramps.

    The weight rises from 0 at ``start`` to 1 at ``start + ramp``, holds, and
    falls back to 0 at ``start + duration`` (requires ``duration >= 2 ramp``).
    """

    start: float
    duration: float
    ramp: float

    @property
    def end(self) -> float:
        return self.start + self.duration

    def weight(self, t: np.ndarray) -> Curve:
        """The weight curve (N,) at times ``t`` and its derivatives."""
        s, e, r = self.start, self.end, self.ramp
        if self.duration - 2.0 * r < 1e-9:
            return min_jerk_path(t, [s, s + r, e], [0.0, 1.0, 0.0])
        return min_jerk_path(t, [s, s + r, e - r, e], [0.0, 1.0, 1.0, 0.0])


@dataclass(frozen=True)
class Excursion:
    """The hand leaving its planned path for a held pose and coming back (the out-of-reach fault).

    Hand position and angles are blended from the plan towards the held pose
    with ``window``'s weight, so every derivative stays analytic and the IMU
    readings stay exact; outside the window the motion is the plan's.

    Attributes
    ----------
    window : MinJerkWindow
    position : (3,) array, m
        Held hand position in frame b.
    angles : (3,) array, rad
        Held hand yaw, pitch, roll about the reference pose.
    wobble : Curve or None
        (N, 3) slow position wobble added to the held position [m].
    """

    window: MinJerkWindow
    position: np.ndarray
    angles: np.ndarray
    wobble: Curve | None = None

    def apply(self, plan: "_Plan") -> "_Plan":
        """The plan with the hand's curves blended towards the held pose."""
        t = plan.time
        w = self.window.weight(t)
        held = constant(t, self.position)
        if self.wobble is not None:
            held = held + self.wobble
        p_tb = blend(plan.p_tb, held, w)
        ang = [blend(c, constant(t, a), w) for c, a in zip((plan.hand_yaw, plan.hand_pitch, plan.hand_roll),
                                                             self.angles)]
        return dataclasses.replace(plan, p_tb=p_tb, hand_yaw=ang[0], hand_pitch=ang[1], hand_roll=ang[2])


def sinusoids(t: np.ndarray, amplitudes, freqs, phases) -> Curve:
    """Sum of sinusoids ``sum_k a_k sin(2 pi f_k t + phi_k)``.

    Parameters
    ----------
    t : (N,) array, s
    amplitudes : (K,) or (K, D) array
    freqs : (K,) array, Hz
    phases : (K,) or (K, D) array, rad

    Returns
    -------
    Curve with x of shape (N,) or (N, D)
    """
    a = np.asarray(amplitudes, dtype=float)
    w = 2.0 * np.pi * np.asarray(freqs, dtype=float)
    ph = np.asarray(phases, dtype=float)
    vector = a.ndim == 2
    if not vector:
        a, ph = a[:, None], ph[:, None]
    arg = w[None, :, None] * t[:, None, None] + ph[None]      # (N, K, D)
    sin, cos = np.sin(arg), np.cos(arg)
    w3 = w[None, :, None]
    x = np.sum(a * sin, axis=1)
    d1 = np.sum(a * w3 * cos, axis=1)
    d2 = np.sum(-a * w3**2 * sin, axis=1)
    if not vector:
        x, d1, d2 = x[:, 0], d1[:, 0], d2[:, 0]
    return Curve(x, d1, d2)


def random_sway(t: np.ndarray, rng: np.random.Generator, amplitude: float, freq_range, dim: int | None = None,
                n_components: int = 3) -> Curve:
    """Slow quasi-random wobble: a few sinusoids of random frequency and phase.

    The component amplitudes are scaled so that their sum (the largest possible
    excursion) equals ``amplitude``.

    Parameters
    ----------
    t : (N,) array, s
    rng : np.random.Generator
    amplitude : float
        Bound of the excursion per component (unit of the curve).
    freq_range : (2,) Hz
    dim : int or None
        None for a scalar curve, else a (N, dim) vector curve.
    """
    shape = (n_components,) if dim is None else (n_components, dim)
    weights = rng.uniform(0.5, 1.0, size=shape)
    weights = amplitude * weights / weights.sum(axis=0)
    freqs = rng.uniform(*freq_range, size=n_components)
    phases = rng.uniform(0.0, 2.0 * np.pi, size=shape)
    return sinusoids(t, weights, freqs, phases)


# --------------------------------------------------------------------------- rotations with rates

_AXES = {"x": 0, "y": 1, "z": 2}


def _axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Rotation matrices about a coordinate axis, (N,) angles [rad] -> (N, 3, 3)."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    R[..., axis, axis] = 1.0
    R[..., i, i] = c
    R[..., j, j] = c
    R[..., i, j] = -s
    R[..., j, i] = s
    return R


def rotation_chain(axes: str, angles: list[Curve], pre=None, post=None):
    """Orientation ``pre @ R_a1(q1) @ ... @ R_an(qn) @ post`` with its body rate and acceleration.

    The body angular velocity of the product ``R = Ri Q`` (Q the rest of the
    chain) is ``Q^T e_i qi' + w_Q``; differentiating that once more gives
    ``Q^T e_i qi'' - w_Q x (Q^T e_i) qi' + w_Q'``. The chain is accumulated
    from the right. Constant ``pre`` does not change the body rate; constant
    ``post`` rotates it into the frame it maps from.

    Parameters
    ----------
    axes : str
        Axis letters, e.g. ``"zyx"``, one per angle.
    angles : list of scalar Curve, rad
    pre, post : (3, 3) arrays or None

    Returns
    -------
    R : (N, 3, 3) array
    w : (N, 3) array, rad/s
        Body-frame angular velocity (in the frame R maps from).
    wdot : (N, 3) array, rad/s^2
        Its time derivative (body-frame components).
    """
    n = angles[0].x.shape[0]
    Q = np.broadcast_to(np.eye(3) if post is None else np.asarray(post, float), (n, 3, 3)).copy()
    w = np.zeros((n, 3))
    wdot = np.zeros((n, 3))
    for letter, q in zip(reversed(axes), reversed(angles)):
        e = np.zeros(3)
        e[_AXES[letter]] = 1.0
        u = np.einsum("nji,j->ni", Q, e)          # Q^T e_i, the axis in the body frame
        wdot = wdot + u * q.d2[:, None] - np.cross(w, u) * q.d1[:, None]
        w = w + u * q.d1[:, None]
        Q = _axis_rotation(_AXES[letter], q.x) @ Q
    if pre is not None:
        Q = np.asarray(pre, float) @ Q
    return Q, w, wdot


# --------------------------------------------------------------------------- motion truth


@dataclass
class MotionTruth:
    """True kinematics of trunk and hand at the sample times.

    Attributes
    ----------
    time : (N,) array, s
    R_gb : (N, 3, 3) array
        Global trunk (base IMU) orientation.
    p_b : (N, 3) array, m
        Base IMU position in frame g.
    w_b, wdot_b : (N, 3) arrays, rad/s and rad/s^2
        Base angular velocity and acceleration in frame b.
    a_b : (N, 3) array, m/s^2
        Base acceleration in frame g.
    p_tb, v_tb, a_tb : (N, 3) arrays, m, m/s, m/s^2
        Hand position relative to the base, in frame b, and its derivatives
        (of the frame-b coordinates).
    R_bt : (N, 3, 3) array
    w_bt : (N, 3) array, rad/s
        Angular velocity of the hand relative to the trunk, frame t.
    """

    time: np.ndarray
    R_gb: np.ndarray
    p_b: np.ndarray
    w_b: np.ndarray
    wdot_b: np.ndarray
    a_b: np.ndarray
    p_tb: np.ndarray
    v_tb: np.ndarray
    a_tb: np.ndarray
    R_bt: np.ndarray
    w_bt: np.ndarray
    gravity: float = GRAVITY

    @property
    def R_gt(self) -> np.ndarray:
        """Global hand orientation R_gb R_bt, (N, 3, 3)."""
        return self.R_gb @ self.R_bt

    @property
    def w_t(self) -> np.ndarray:
        """Hand angular velocity w.r.t. inertial space in frame t: R_bt^T w_b + w_bt, (N, 3) rad/s."""
        return np.einsum("nji,nj->ni", self.R_bt, self.w_b) + self.w_bt

    @property
    def a_t(self) -> np.ndarray:
        """Hand acceleration in frame g, (N, 3) m/s^2.

        ``p_t = p_b + R_gb p_tb`` differentiated twice: the relative acceleration
        plus Coriolis, angular-acceleration and centripetal terms of the turning trunk.
        """
        w, p = self.w_b, self.p_tb
        rel = (self.a_tb + 2.0 * np.cross(w, self.v_tb) + np.cross(self.wdot_b, p)
               + np.cross(w, np.cross(w, p)))
        return self.a_b + np.einsum("nij,nj->ni", self.R_gb, rel)

    def _specific_force(self, R_gx: np.ndarray, a_g: np.ndarray) -> np.ndarray:
        g_g = np.array([0.0, 0.0, -self.gravity])
        return np.einsum("nji,nj->ni", R_gx, a_g - g_g)

    @property
    def f_b(self) -> np.ndarray:
        """Base specific force R_gb^T (a_b - g_g) in frame b, (N, 3) m/s^2."""
        return self._specific_force(self.R_gb, self.a_b)

    @property
    def f_t(self) -> np.ndarray:
        """Hand specific force R_gt^T (a_t - g_g) in frame t, (N, 3) m/s^2."""
        return self._specific_force(self.R_gt, self.a_t)


# --------------------------------------------------------------------------- options


@dataclass
class MotionOptions:
    """Parameters of the simulated subject and tasks (SI units, angles in degrees).

    Ranges are (low, high) of uniform draws. Defaults are calibrated so that the
    magnet's SNR statistics resemble the paper's (see the package report).

    Attributes
    ----------
    rest_duration : float, s
        Subject still at the start (both units at rest) before the task begins.
    pivot_to_base : (3,) m
        Base IMU relative to the trunk's pivot point in the seat, in the heading
        frame (x forward, y left, z up): sternum in front of the spine (turning
        about the long axis moves it on a circle) and above the hips (leaning moves it).
    base_lean_deg : (2,) range
        Habitual forward lean of the trunk.
    sway_position : float, m
        Amplitude of the trunk's postural sway (translation) in conditions 1 and 2.
    sway_angle_deg : float
        Amplitude of the trunk's postural sway (each angle) in condition 1.
    sway_freq : (2,) Hz
    tremor_position : float, m
        Amplitude of the hand's postural tremor relative to the trunk.
    tremor_angle_deg : float
    tremor_freq : (2,) Hz
    reach_distance : (2,) m
        Condition 1: distance of the reach targets from the base IMU.
    reach_azimuth_deg, reach_elevation_deg : (2,) ranges
        Condition 1: direction of the targets (azimuth from straight ahead to the
        right, elevation up).
    reach_peak_speed : (2,) m/s
    reach_dwell_far, reach_dwell_near : (2,) s
        Condition 1: pause at the target and near the chest.
    home_position : (3,) m
        Centre of the near-chest positions of the hand, frame b.
    home_jitter : (3,) m
        Half-widths of the uniform spread around ``home_position``.
    hold_position : (3,) m, hold_jitter : (3,) m
        Condition 2: where the hand is held, frame b.
    turn_amplitude_deg : (2,) range
        Condition 2: extremes of the trunk rotation about the long axis.
    turn_peak_rate : (2,) rad/s
        Condition 2: peak rate of each turn.
    turn_dwell : (2,) s
        Condition 2: pause at the extremes of the turn.
    pick_forward, pick_down, pick_lateral : (2,) m
        Condition 3: hand position at a pick/place spot relative to the trunk
        (forward = z_b, down = -x_b, lateral = y_b to the right).
    pick_far_probability : float
        Condition 3: share of spots placed farther away (``pick_far_forward``).
    pick_far_forward : (2,) m
    pick_turn_deg, pick_lean_deg : (2,) ranges
        Condition 3: trunk turn (either side) and forward lean towards a spot.
    pick_peak_speed : (2,) m/s
    pick_dwell : (2,) s
    hand_yaw_deg, hand_pitch_deg, hand_roll_deg : float
        Bounds of the hand's orientation changes about its reference pose.
    """

    rest_duration: float = 1.0
    pivot_to_base: tuple = (0.12, -0.08, 0.45)
    base_lean_deg: tuple = (2.0, 8.0)
    sway_position: float = 0.002
    sway_angle_deg: float = 0.5
    sway_freq: tuple = (0.08, 0.4)
    tremor_position: float = 0.001
    tremor_angle_deg: float = 0.5
    tremor_freq: tuple = (0.5, 3.0)
    reach_distance: tuple = (0.45, 0.70)
    reach_azimuth_deg: tuple = (-30.0, 60.0)
    reach_elevation_deg: tuple = (-35.0, 35.0)
    reach_peak_speed: tuple = (1.0, 1.5)
    reach_dwell_far: tuple = (0.3, 0.9)
    reach_dwell_near: tuple = (0.5, 1.3)
    home_position: tuple = (-0.06, -0.06, 0.13)
    home_jitter: tuple = (0.04, 0.04, 0.03)
    hold_position: tuple = (-0.07, -0.08, 0.20)
    hold_jitter: tuple = (0.03, 0.03, 0.02)
    turn_amplitude_deg: tuple = (30.0, 45.0)
    turn_peak_rate: tuple = (1.3, 1.7)
    turn_dwell: tuple = (0.0, 0.15)
    pick_forward: tuple = (0.12, 0.22)
    pick_down: tuple = (0.04, 0.16)
    pick_lateral: tuple = (-0.15, 0.12)
    pick_far_probability: float = 0.1
    pick_far_forward: tuple = (0.30, 0.40)
    pick_turn_deg: tuple = (10.0, 30.0)
    pick_lean_deg: tuple = (5.0, 25.0)
    pick_peak_speed: tuple = (0.7, 1.2)
    pick_dwell: tuple = (0.3, 0.8)
    hand_yaw_deg: float = 25.0
    hand_pitch_deg: float = 20.0
    hand_roll_deg: float = 20.0


# --------------------------------------------------------------------------- frames

#: R_hb: base axes (x up, y right, z forward) in the trunk's heading frame (x forward, y left, z up).
R_HB = np.array([[0.0, 0.0, 1.0],
                 [0.0, -1.0, 0.0],
                 [1.0, 0.0, 0.0]])
#: R_bt of the reference hand pose: palm down, fingers forward (t_x = z_b, t_y = -y_b, t_z = x_b).
R_BT0 = np.array([[0.0, 0.0, 1.0],
                  [0.0, -1.0, 0.0],
                  [1.0, 0.0, 0.0]])


@dataclass
class _Plan:
    """Scalar and vector curves describing one trial before they are combined."""

    time: np.ndarray      # sample times [s]
    yaw: Curve            # trunk heading [rad]
    lean: Curve           # trunk forward lean [rad]
    roll: Curve           # trunk sideways tilt [rad]
    pivot: Curve          # trunk pivot in frame g [m]
    p_tb: Curve           # hand position in frame b [m]
    hand_yaw: Curve       # hand angles about its reference pose [rad]
    hand_pitch: Curve
    hand_roll: Curve
    heading: float = 0.0  # initial global heading of the trunk [rad]


def combine(plan: _Plan, opts: MotionOptions, gravity: float = GRAVITY) -> MotionTruth:
    """Turn a plan of curves into the rigid-body kinematics of trunk and hand.

    The base IMU sits at ``pivot + R_gh d`` with ``d`` = ``opts.pivot_to_base``
    and ``R_gh`` the heading-frame orientation, so its acceleration is
    ``pivot'' + R_gh (w' x d + w x (w x d))`` with the body rates of R_gh.
    """
    R_gh, w_h, wdot_h = rotation_chain("zyx", [plan.yaw, plan.lean, plan.roll])
    d = np.asarray(opts.pivot_to_base, dtype=float)
    p_b = plan.pivot.x + R_gh @ d
    a_b = plan.pivot.d2 + np.einsum("nij,nj->ni", R_gh, np.cross(wdot_h, d) + np.cross(w_h, np.cross(w_h, d)))
    R_gb = R_gh @ R_HB
    # Constant right factor R_hb: the body rates rotate into frame b.
    w_b = w_h @ R_HB
    wdot_b = wdot_h @ R_HB
    R_bt, w_bt, _ = rotation_chain("zyx", [plan.hand_yaw, plan.hand_pitch, plan.hand_roll], pre=R_BT0)
    return MotionTruth(
        time=plan.time, R_gb=R_gb, p_b=p_b, w_b=w_b, wdot_b=wdot_b, a_b=a_b,
        p_tb=plan.p_tb.x, v_tb=plan.p_tb.d1, a_tb=plan.p_tb.d2, R_bt=R_bt, w_bt=w_bt, gravity=gravity,
    )


# --------------------------------------------------------------------------- scenarios


def _uniform(rng: np.random.Generator, bounds, size=None):
    lo, hi = bounds
    return rng.uniform(lo, hi, size=size)


def _deg(x):
    return np.deg2rad(x)


def _trunk_sway(t, rng, opts: MotionOptions, angle_deg: float):
    """Postural sway of the trunk: three slow angle wobbles and a translation wobble of the pivot."""
    amp = _deg(angle_deg)
    yaw = random_sway(t, rng, amp, opts.sway_freq)
    lean = random_sway(t, rng, amp, opts.sway_freq)
    roll = random_sway(t, rng, amp, opts.sway_freq)
    pos = random_sway(t, rng, opts.sway_position, opts.sway_freq, dim=3)
    return yaw, lean, roll, pos


def _hand_tremor(t, rng, opts: MotionOptions):
    """Small position and angle wobble of the hand relative to the trunk."""
    pos = random_sway(t, rng, opts.tremor_position, opts.tremor_freq, dim=3)
    ang = random_sway(t, rng, _deg(opts.tremor_angle_deg), opts.tremor_freq, dim=3)
    return pos, ang


def _segment_time(distance: float, peak_speed: float, minimum: float = 0.25) -> float:
    """Duration of a minimum-jerk move of ``distance`` with the given peak speed."""
    return max(MIN_JERK_PEAK * distance / peak_speed, minimum)


def _home(rng, opts: MotionOptions) -> np.ndarray:
    return np.asarray(opts.home_position) + rng.uniform(-1, 1, 3) * np.asarray(opts.home_jitter)


def _hand_angles_towards(p: np.ndarray, rng, opts: MotionOptions) -> np.ndarray:
    """Hand yaw, pitch, roll [rad] for a hand at ``p`` (frame b): pointing roughly where it reaches.

    Yaw about t_z (= up) follows the lateral direction, pitch about t_y follows
    the elevation, both with a random share; roll is random.
    """
    az = np.arctan2(p[1], max(p[2], 0.05))        # to the right is positive y_b
    el = np.arctan2(p[0], np.hypot(p[1], p[2]))
    lim = _deg(np.array([opts.hand_yaw_deg, opts.hand_pitch_deg, opts.hand_roll_deg]))
    # t_z = up and t_x = forward: turning to the right (+y_b) is a negative yaw about t_z
    # (t_y points left); raising the fingers is a negative pitch about t_y.
    yaw = np.clip(-0.6 * az + rng.uniform(-0.3, 0.3) * lim[0], -lim[0], lim[0])
    pitch = np.clip(-0.5 * el + rng.uniform(-0.3, 0.3) * lim[1], -lim[1], lim[1])
    roll = rng.uniform(-1, 1) * lim[2]
    return np.array([yaw, pitch, roll])


def _reach_target(rng, opts: MotionOptions) -> np.ndarray:
    """A condition-1 reach target in frame b: a random direction in front, far from the chest."""
    dist = _uniform(rng, opts.reach_distance)
    az = _deg(_uniform(rng, opts.reach_azimuth_deg))
    el = _deg(_uniform(rng, opts.reach_elevation_deg))
    return dist * np.array([np.sin(el), np.cos(el) * np.sin(az), np.cos(el) * np.cos(az)])


def _hand_curves(t, knot_t, knot_p, knot_a, rng, opts: MotionOptions):
    """Hand position and angle curves through knots, plus tremor."""
    pos_tremor, ang_tremor = _hand_tremor(t, rng, opts)
    p = min_jerk_path(t, knot_t, knot_p) + pos_tremor
    ang = min_jerk_path(t, knot_t, knot_a) + ang_tremor
    return p, ang.column(0), ang.column(1), ang.column(2)


def _condition_reaching(t, rng, opts: MotionOptions) -> _Plan:
    """Condition 1: static trunk, hand reaching as far as it can and returning near the chest."""
    duration = t[-1]
    # The hand starts resting on the desk, away from the chest (as in the paper's Fig. 4).
    start = _reach_target(rng, opts) * np.array([0.0, 1.0, 0.75]) + np.array([-0.3, 0.0, 0.0])
    knot_t, knot_p, knot_a = [0.0, opts.rest_duration], [start, start], []
    a0 = _hand_angles_towards(start, rng, opts)
    knot_a += [a0, a0]
    p, now, far = start, opts.rest_duration, True
    # A subject's pace differs from trial to trial: one pause-length factor per trial and pause kind.
    pace_near, pace_far = rng.uniform(0.7, 1.3, size=2)
    while now < duration:
        # Alternate: to a point near the chest, pause, out to a far target, pause.
        nxt = _home(rng, opts) if far else _reach_target(rng, opts)
        dwell = pace_near * _uniform(rng, opts.reach_dwell_near) if far else pace_far * _uniform(rng, opts.reach_dwell_far)
        T = _segment_time(np.linalg.norm(nxt - p), _uniform(rng, opts.reach_peak_speed))
        ang = _hand_angles_towards(nxt, rng, opts)
        knot_t += [now + T, now + T + dwell]
        knot_p += [nxt, nxt]
        knot_a += [ang, ang]
        p, now, far = nxt, now + T + dwell, not far
    p_tb, hy, hp, hr = _hand_curves(t, knot_t, knot_p, knot_a, rng, opts)
    yaw, lean, roll, pivot = _trunk_sway(t, rng, opts, opts.sway_angle_deg)
    heading = _uniform(rng, (0.0, 2.0 * np.pi))
    lean0 = _deg(_uniform(rng, opts.base_lean_deg))
    return _Plan(
        time=t, yaw=yaw + constant(t, heading), lean=lean + constant(t, lean0), roll=roll,
        pivot=pivot + constant(t, _PIVOT), p_tb=p_tb, hand_yaw=hy, hand_pitch=hp, hand_roll=hr,
        heading=heading,
    )


def _condition_turning(t, rng, opts: MotionOptions) -> _Plan:
    """Condition 2: trunk turning about its long axis, hand held still relative to the trunk."""
    duration = t[-1]
    # Turns between alternating extremes; each a minimum-jerk move at a drawn peak rate.
    side = rng.choice([-1.0, 1.0])
    knot_t, knot_y, now, y = [0.0, opts.rest_duration], [0.0, 0.0], opts.rest_duration, 0.0
    while now < duration:
        target = side * _deg(_uniform(rng, opts.turn_amplitude_deg))
        rate = _uniform(rng, opts.turn_peak_rate)
        # The first turn is half as wide: a slower start keeps its acceleration like the others'.
        T = _segment_time(abs(target - y), rate if y != 0.0 else 0.6 * rate)
        dwell = _uniform(rng, opts.turn_dwell)
        knot_t += [now + T, now + T + max(dwell, 1e-3)]
        knot_y += [target, target]
        y, now, side = target, now + T + max(dwell, 1e-3), -side
    turn = min_jerk_path(t, knot_t, knot_y)
    yaw, lean, roll, pivot = _trunk_sway(t, rng, opts, 0.5 * opts.sway_angle_deg)
    heading = _uniform(rng, (0.0, 2.0 * np.pi))
    lean0 = _deg(_uniform(rng, opts.base_lean_deg))
    hold = np.asarray(opts.hold_position) + rng.uniform(-1, 1, 3) * np.asarray(opts.hold_jitter)
    a0 = _hand_angles_towards(hold, rng, opts) * 0.5
    p_tb, hy, hp, hr = _hand_curves(t, [0.0, duration + 1.0], [hold, hold], [a0, a0], rng, opts)
    return _Plan(
        time=t, yaw=turn + yaw + constant(t, heading), lean=lean + constant(t, lean0), roll=roll,
        pivot=pivot + constant(t, _PIVOT), p_tb=p_tb, hand_yaw=hy, hand_pitch=hp, hand_roll=hr,
        heading=heading,
    )


def _pick_spot(rng, opts: MotionOptions, side: float):
    """Hand position (frame b) and trunk turn/lean [rad] for one pick or place spot."""
    far = rng.uniform() < opts.pick_far_probability
    forward = _uniform(rng, opts.pick_far_forward if far else opts.pick_forward)
    p = np.array([-_uniform(rng, opts.pick_down), _uniform(rng, opts.pick_lateral), forward])
    turn = side * _deg(_uniform(rng, opts.pick_turn_deg))
    lean = _deg(_uniform(rng, opts.pick_lean_deg))
    return p, turn, lean


def _condition_pick_place(t, rng, opts: MotionOptions) -> _Plan:
    """Condition 3: trunk and hand moving together between pick and place spots on the desk."""
    duration = t[-1]
    lean0 = _deg(_uniform(rng, opts.base_lean_deg))
    p = _home(rng, opts)
    a = _hand_angles_towards(p, rng, opts)
    knot_t, knot_p, knot_a = [0.0, opts.rest_duration], [p, p], [a, a]
    knot_turn, knot_lean = [0.0, 0.0], [lean0, lean0]
    now, side = opts.rest_duration, rng.choice([-1.0, 1.0])
    while now < duration:
        nxt, turn, lean = _pick_spot(rng, opts, side)
        T = _segment_time(np.linalg.norm(nxt - p), _uniform(rng, opts.pick_peak_speed), minimum=0.6)
        # Turning the trunk through a large angle also takes time.
        T = max(T, MIN_JERK_PEAK * abs(turn - knot_turn[-1]) / 1.2)
        dwell = _uniform(rng, opts.pick_dwell)
        ang = _hand_angles_towards(nxt, rng, opts)
        ang[1] = abs(ang[1]) * 0.5 + _deg(10.0)  # fingers tilted down towards the desk
        knot_t += [now + T, now + T + dwell]
        knot_p += [nxt, nxt]
        knot_a += [ang, ang]
        knot_turn += [turn, turn]
        knot_lean += [lean0 + lean, lean0 + lean]
        p, now, side = nxt, now + T + dwell, -side
    p_tb, hy, hp, hr = _hand_curves(t, knot_t, knot_p, knot_a, rng, opts)
    yaw, lean_sway, roll, pivot = _trunk_sway(t, rng, opts, 0.5 * opts.sway_angle_deg)
    heading = _uniform(rng, (0.0, 2.0 * np.pi))
    return _Plan(
        time=t, yaw=min_jerk_path(t, knot_t, knot_turn) + yaw + constant(t, heading),
        lean=min_jerk_path(t, knot_t, knot_lean) + lean_sway, roll=roll,
        pivot=pivot + constant(t, _PIVOT), p_tb=p_tb, hand_yaw=hy, hand_pitch=hp, hand_roll=hr,
        heading=heading,
    )


#: Trunk pivot (seat) in frame g [m]; the global origin is on the floor below it.
_PIVOT = np.array([0.0, 0.0, 0.75])

_SCENARIOS = {1: _condition_reaching, 2: _condition_turning, 3: _condition_pick_place}


def simulate_motion(condition: int, time: np.ndarray, opts: MotionOptions, rng: np.random.Generator,
                    gravity: float = GRAVITY, excursion: Excursion | None = None) -> MotionTruth:
    """True trunk and hand kinematics of one trial.

    Parameters
    ----------
    condition : int
        1 (static trunk, reaching hand), 2 (turning trunk, still hand) or 3 (pick and place).
    time : (N,) array, s
        Sample times, starting at 0.
    opts : MotionOptions
    rng : np.random.Generator
    gravity : float, m/s^2
    excursion : Excursion or None
        Hand excursion out of the magnet's reach (a simulator fault); it
        uses no draws of ``rng``, so the rest of the motion is unchanged.

    Returns
    -------
    MotionTruth
    """
    plan = _SCENARIOS[condition](np.asarray(time, dtype=float), rng, opts)
    if excursion is not None:
        plan = excursion.apply(plan)
    return combine(plan, opts, gravity)
