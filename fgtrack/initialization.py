"""Initial state of the tracking filter (and a starting point for the smoother).

The paper starts from zero position with a large covariance and needs about 10 s
to converge. When the magnet is within reach of the magnetometers at the start
we do better by solving for the starting pose directly:

1. **Inclination** of trunk and hand from their accelerometers (averaged over
   the first samples; a unit at rest reads ``R_gx^T (0, 0, g)``).
2. **Position, relative heading and earth field** by multi-start nonlinear
   least squares of the magnetometer model (:func:`fgtrack.models.magnetic.magnetometer_model`)
   to the averaged first magnetometer samples. The unknowns are ``p_tb`` (3),
   the hand's heading relative to the trunk about the vertical (1) and the
   earth field in frame b (3); the inclinations fix the other two degrees of
   freedom of ``R_bt``. A vectorised evaluation over a grid of candidate
   positions and headings (the earth field solved linearly for each) picks the
   starts for :func:`scipy.optimize.least_squares`.
3. **Heading** of the trunk from the fitted earth field: frame g has x along the
   field's horizontal component, so ``R_gb``'s yaw is chosen to make ``B_g``'s y
   component zero (the gauge the filter keeps).

The fit counts as having found the magnet when it explains the readings
clearly better than the earth field alone and is consistent with the model's
noise (:meth:`FitResult.found`). If not (the magnet out of reach, or fewer
than three magnetometers to separate it from the earth field) the position
starts at zero with a large covariance, as in the paper, and the earth field is
taken from the median of the magnetometers.

:class:`PoseFit` and :func:`solve_pose_fit` are the reusable parts: the filter
calls them again (with its own orientations and earth field, a single sample)
to locate the magnet when it comes into reach or after a big error.

With one magnetometer a sample has 3 readings for the position and the hand's
heading (4 unknowns even with the earth field known), so it is explained by a
family of poses, not one: :func:`pose_candidates` samples that family (a grid
of relative headings, every distinct position solution at each), and
:mod:`fgtrack.acquisition` picks the true member over a window of samples,
as the hand moves and turns, by running the filter from each. Without a fix
the earth field is taken from the first readings with a large uncertainty
(``sigma_earth_field_unseen``): with fewer than three magnetometers they cannot
tell the magnet's field from the earth's.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.special import chdtri

from fgtrack.models.magnetic import MagneticParams, earth_field_reading, magnetometer_model
from fgtrack.models.noise import NoiseParameters, magnetometer_sigma
from fgtrack.rotations import exp_so3

_EZ = np.array([0.0, 0.0, 1.0])


@dataclass
class InitOptions:
    """Options of the initialisation.

    Attributes
    ----------
    n_samples : int
        Leading samples averaged for the inclinations and the magnetic fit
        (3 samples = 50 ms at 60 Hz: short enough for a hand moving at a few
        cm/s to blur the readings less than the model errors).
    min_detection : float
        The fit counts as having found the magnet only if it lowers the weighted
        residual sum of squares of the earth-field-only explanation by at least
        this much (100: a 10-sigma detection) ...
    fit_quantile : float
        ... and its weighted residual is below this chi-square quantile.
    visible_snr : float
        The filter tries to (re)locate the magnet when the magnetometers'
        readings spread (in frame b, about their median) by this many times
        the per-axis sigma of an earth-field-only reading.
    n_starts : int
        Best grid candidates refined by least squares.
    radii : tuple of float, m
        Distances of the candidate grid from the centre of the magnetometers.
    n_headings : int
        Candidate relative headings, evenly spaced over 360 deg.
    sigma_position_found, sigma_position_lost : float, m
        1-sigma of the initial position when the fit found the magnet (added to
        the fit's own covariance, for model errors) / when not.
    sigma_angle : float, rad
        Initial 1-sigma of both orientations' error angles (inclination from a
        biased accelerometer, heading from the fit).
    sigma_relative_heading_lost : float, rad
        Initial 1-sigma of the relative orientation when the magnet was not found
        (its heading about the vertical is then a guess).
    sigma_velocity_still, sigma_velocity_moving : float, m/s
        Initial velocity 1-sigma when both units start still / not.
    sigma_earth_field : float
        Initial 1-sigma of B_g's x and z components, relative to its norm.
    sigma_earth_field_unseen : float
        The same when the magnet was not found and fewer than three
        magnetometers read in full: the starting readings may then hold the
        magnet's field (one magnetometer cannot tell it from the earth's), so
        the earth field and the trunk heading taken from them are a guess.
    acquisition_headings : int
        Relative headings at which :func:`pose_candidates` samples the family
        of poses that explain one sample, when the sample alone cannot
        locate the magnet (fewer than 6 valid axes; :mod:`fgtrack.acquisition`).
    acquisition_starts : int
        Grid starts refined per heading there.
    acquisition_max_hypotheses : int
        At most this many candidates (the best explained) are run.
    acquisition_nis_cap : float
        A copy's score adds each magnetometer's innovation NIS, capped at this.
    acquisition_prune_margin : float
        Copies scoring more than this above the best are dropped (a likelihood
        ratio below ``exp(-margin / 2)``).
    acquisition_window_min_s, acquisition_window_max_s : float, s
        The best copy is adopted once every survivor agrees with it, after at
        least the first; at the second an undecided bank is dropped.
    acquisition_cluster_radius : float, m
        Survivors within this of the best copy's position agree with it.
    acquisition_snr : float
        A bank starts only when the reading minus the filter's earth field is
        this many times that field's 1-sigma (:func:`fgtrack.acquisition.magnet_stands_out`).
    acquisition_earth_floor : float
        With one magnetometer, the earth field learned without a fix is trusted
        to no better than this 1-sigma, relative to its norm (the magnet's
        unseen field; :func:`fgtrack.acquisition.earth_field_floor`).
    acquisition_nis_mean : float
        The adopted copy's mean capped NIS per axis must not exceed this
        (a consistent copy's is about 1).
    ambiguous_fit_bank : bool
        With two or more magnetometers, a fix whose sample leaves
        alternatives (:attr:`FitResult.alternatives`: a runner-up of similar
        cost, the dipole's mirror image, a loose fit of a far or weak magnet) starts a bank of
        hypotheses (:mod:`fgtrack.acquisition`) from the fix and the
        alternatives, as with one magnetometer; the filter runs on from the
        best fit meanwhile, and keeps it if the bank cannot decide.
    acquisition_hold_calibration : bool
        A bank's candidates hold the calibration states at the filter's
        values (consider states) until one is adopted, so that a wrong
        candidate cannot be made to fit by the maps. The filter's own fix
        (run as one of the hypotheses when it has one) keeps them free.
        Off by default: held, the candidates lose to a wrong fix that the
        maps partly explain, and the calibration's departure from its prior
        is what refutes such a fix (independent check, free against held:
        `uT 50 Hz` seeds 1 and 2 5.7 and 5.6 against 7.3 mm, one magnetometer
        seed 1 25 against 128 mm).
    acquisition_profile : tuple of float
        Where a loose fit's profile is sampled, in sigmas along its least
        determined direction (empty: not sampled).
    correlate_calibration : bool
        A filter started from a fit gives the pose the fit's dependence on the
        calibration it assumed, as covariance with the calibration states
        (:meth:`fgtrack.ekf.ErrorStateEkf.correlate_pose_with_calibration`).
    refit_earth_field : bool
        The filter's first fix after a start without one fits the earth field
        with the pose (three or more magnetometers) and restarts the trunk's
        heading from it (:meth:`fgtrack.ekf.ErrorStateEkf.restart_earth_field`): the
        field learned without a fix holds the part of a far magnet's field that
        is the same at every magnetometer.
    calibration_hold_s : float, s
        When the first samples locate the magnet, the filter holds the
        magnetometers' calibration maps and the moment scale at their priors
        for this long (consider states: their uncertainty enters every
        update, their values do not move), so that an error of the first
        pose is corrected by the pose and not absorbed by the calibration.
        (Not after a later re-acquisition: a wrong fix there must stay free
        to be absorbed and replaced.) Default 0 (estimated from the start):
        held, the uncorrected calibration errors pull the pose meanwhile, so
        the first seconds lose accuracy, and what the hold gains later on a
        loose first fit (a far hand at rest) shows only over long recordings.
    calibration_hold_lost : bool
        While the filter has no fix (``lost``) the calibration states are
        held the same way. The readings then hold the magnet's field, which
        the earth-field-only model leaves out (about 1 uT at the board from a
        magnet 50 cm away, more than the residual map errors' effect on the
        earth field): learned from them, the maps take it up,
        with a confidence the white model-error terms overstate, and carry it
        into the first fix, which the filter then keeps. Held, they learn
        from the first fix on (independent check, `far reaches` seed 0:
        35.8 mm not held, 9.6 mm held).
    """

    n_samples: int = 3
    min_detection: float = 100.0
    fit_quantile: float = 0.9999
    n_starts: int = 4
    radii: tuple = (0.08, 0.15, 0.25, 0.4)
    n_headings: int = 8
    visible_snr: float = 5.0
    sigma_position_found: float = 0.01
    sigma_position_lost: float = 0.3
    sigma_angle: float = np.deg2rad(3.0)
    sigma_relative_heading_lost: float = np.deg2rad(30.0)
    sigma_velocity_still: float = 0.05
    sigma_velocity_moving: float = 0.5
    sigma_earth_field: float = 0.05
    sigma_earth_field_unseen: float = 0.3
    acquisition_headings: int = 12
    acquisition_starts: int = 6
    acquisition_max_hypotheses: int = 32
    acquisition_nis_cap: float = 25.0
    acquisition_prune_margin: float = 30.0
    acquisition_window_min_s: float = 1.0
    acquisition_window_max_s: float = 8.0
    acquisition_cluster_radius: float = 0.03
    acquisition_nis_mean: float = 3.0
    acquisition_snr: float = 5.0
    acquisition_earth_floor: float = 0.05
    ambiguous_fit_bank: bool = True
    acquisition_hold_calibration: bool = False
    acquisition_profile: tuple = (-2.0, -1.0, 1.0, 2.0)
    correlate_calibration: bool = True
    refit_earth_field: bool = True
    calibration_hold_s: float = 0.0
    calibration_hold_lost: bool = True


@dataclass
class InitialState:
    """Starting point of the filter.

    Attributes
    ----------
    p_tb, v_tb : (3,) arrays, m and m/s
    R_bt, R_gb : (3, 3) arrays
    B_g : (3,) array, unit of /mag; ``B_g[1] == 0`` (heading gauge)
    magnet_found : bool
        Whether the magnetic fit located the magnet.
    cost : float
        Weighted residual sum of squares of the fit (NaN when not run).
    cov_pose : (6, 6) array
        Covariance of ``(p_tb [m], dtheta_bt [rad])``, correlated through the fit.
    sigma_velocity : float, m/s
    sigma_earth_field : float
        Initial 1-sigma of B_g's x and z components, relative to its norm.
    cov_gb : (3, 3) array, rad^2
        Covariance of R_gb's error angle.
    pose_per_calibration : (6, 12 L + 4) array or None
        The fit's error in ``(p_tb, dtheta_bt)`` per error of the calibration
        it assumed (:attr:`FitResult.pose_per_calibration`); None without a fit.
    alternatives : list of Candidate
        Other poses that explain the first samples about as well
        (:attr:`FitResult.alternatives`): the start is ambiguous if any.
    """

    p_tb: np.ndarray
    v_tb: np.ndarray
    R_bt: np.ndarray
    R_gb: np.ndarray
    B_g: np.ndarray
    magnet_found: bool
    cost: float
    cov_pose: np.ndarray
    sigma_velocity: float
    sigma_earth_field: float = InitOptions.sigma_earth_field
    cov_gb: np.ndarray = None
    pose_per_calibration: np.ndarray | None = None
    alternatives: list = field(default_factory=list)

    def __post_init__(self):
        if self.cov_gb is None:
            self.cov_gb = InitOptions.sigma_angle**2 * np.eye(3)


def tilt_rotation(f: np.ndarray) -> np.ndarray:
    """A rotation ``R_gx`` with zero yaw under which specific force ``f`` is gravity.

    The smallest rotation taking the measured up direction ``f / |f|`` (frame x)
    onto the z axis of frame g; any yaw ``Rz(psi) R_gx`` reads the same.

    Parameters
    ----------
    f : (3,) array, m/s^2
        Specific force of a unit at rest, in its own frame.

    Returns
    -------
    (3, 3) array
    """
    u = f / np.linalg.norm(f)
    axis = np.cross(u, _EZ)
    s, c = np.linalg.norm(axis), float(u @ _EZ)
    if s < 1e-9:
        # Already up, or upside down (then half a turn about x).
        return np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    return exp_so3(axis / s * np.arctan2(s, c))


def rot_z(psi: float) -> np.ndarray:
    """Rotation by ``psi`` [rad] about z, (3, 3)."""
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def heading_from_field(R_tilt_b: np.ndarray, B_b: np.ndarray):
    """Trunk orientation and earth field in frame g from the field in frame b.

    Parameters
    ----------
    R_tilt_b : (3, 3) array
        Zero-yaw trunk orientation (from :func:`tilt_rotation`).
    B_b : (3,) array
        Earth field in frame b.

    Returns
    -------
    R_gb : (3, 3) array
        ``Rz(psi) R_tilt_b`` with psi making the field's y component in g zero.
    B_g : (3,) array
        ``(B_h, 0, B_z)`` with ``B_h >= 0``.
    """
    h = R_tilt_b @ B_b
    psi = np.arctan2(-h[1], h[0])
    return rot_z(psi) @ R_tilt_b, np.array([np.hypot(h[0], h[1]), 0.0, h[2]])


def mean_readings(x: np.ndarray) -> np.ndarray:
    """Mean over the first axis ignoring NaN rows; NaN where no sample is finite.

    Parameters
    ----------
    x : (n, ...) array

    Returns
    -------
    (...) array
    """
    ok = np.isfinite(x)
    count = ok.sum(axis=0)
    total = np.where(ok, x, 0.0).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), np.nan)


def earth_field_b(y: np.ndarray, params: MagneticParams, use=None) -> np.ndarray:
    """Earth field in frame b from magnetometer readings, ignoring the magnet.

    Each magnetometer's reading mapped into frame b (``(A_l R_bl^T)^{-1} y_l``);
    the median over magnetometers resists one sensor near the magnet.

    Parameters
    ----------
    y : (L, 3) array, unit of /mag (NaN rows ignored)
    params : MagneticParams
    use : (L,) bool array, optional

    Returns
    -------
    (3,) array
    """
    M = params.calibration @ np.swapaxes(params.mag_rotation, -1, -2)
    ok = np.all(np.isfinite(y), axis=1) if use is None else use
    if not np.any(ok):
        return earth_field_b_axes(y, params)
    z = np.linalg.solve(M[ok], y[ok][..., None])[..., 0]
    return np.median(z, axis=0)


def earth_field_b_axes(y: np.ndarray, params: MagneticParams) -> np.ndarray:
    """Least-squares earth field in frame b from the finite axes of the readings, (3,).

    For readings where no magnetometer has all three axes (e.g. one axis of
    each saturated): every finite axis is a linear equation ``y_li = (M_l B_b)_i``.
    Not robust to the magnet like the median of :func:`earth_field_b`; NaN
    when fewer than three axes are finite.
    """
    M = params.calibration @ np.swapaxes(params.mag_rotation, -1, -2)
    ok = np.isfinite(y)
    if np.count_nonzero(ok) < 3:
        return np.full(3, np.nan)
    A = M[ok]                                        # (n, 3): the rows of the valid axes
    sol, _, rank, _ = np.linalg.lstsq(A, y[ok], rcond=None)
    return sol if rank == 3 else np.full(3, np.nan)


@dataclass
class PoseFit:
    """One magnetic pose-fit problem: readings, fixed orientations and which unknowns are free.

    The unknowns are ``p_tb`` (3), optionally the hand's heading ``dpsi`` about
    the vertical (1) and optionally the earth field in frame b (3), in that
    order in the parameter vector. The relative orientation is
    ``R_bt(dpsi) = R_ref_b^T Rz(dpsi) R_ref_t``: at the start ``R_ref_b``,
    ``R_ref_t`` are the zero-yaw inclinations of trunk and hand; when the filter
    re-acquires the magnet they are its current ``R_gb`` and ``R_gb R_bt``.

    Attributes
    ----------
    y : (L, 3) array, unit of /mag (anything where ``valid`` is false)
    valid : (L, 3) bool array
        Finite, unsaturated axes.
    saturated : (L, 3) array of -1, 0, +1, optional
        Axes clipped at ``-limit`` / ``+limit`` (left out of ``valid``); their
        predictions are kept beyond the limit by a one-sided (hinge)
        residual, which resolves fits that the remaining axes leave ambiguous.
    limit : float
        The saturation limit, unit of /mag.
    R_ref_b, R_ref_t : (3, 3) arrays
    params : MagneticParams
    noise : NoiseParameters
    unit_per_uT : float
    fit_heading : bool
    B_b : (3,) array or None
        The earth field in frame b if known (then not fitted).
    orientation_sigma : float, rad
        Uncertainty of the fixed part of ``R_bt`` (its inclination), carried
        into the weights as a model error of ``orientation_sigma`` times the
        magnet's field: otherwise a good fit with a slightly wrong tilt would
        fail the consistency test when the sensors' noise is small.
    """

    y: np.ndarray
    valid: np.ndarray
    R_ref_b: np.ndarray
    R_ref_t: np.ndarray
    params: MagneticParams
    noise: NoiseParameters
    unit_per_uT: float
    fit_heading: bool = True
    B_b: np.ndarray | None = None
    orientation_sigma: float = 0.0
    saturated: np.ndarray | None = None
    limit: float = np.inf

    def censored(self, y_pred: np.ndarray, sig: np.ndarray) -> np.ndarray:
        """Weighted violations of the saturated axes, (..., L, 3): zero where consistent.

        A saturated axis (``saturated`` +1 / -1: clipped at ``+-limit``) says
        that the field's component is beyond the limit; a prediction inside it
        is penalised by its distance to the limit in units of the model sigma.
        """
        if self.saturated is None:
            return np.zeros(np.shape(y_pred))
        gap = self.limit - self.saturated * y_pred
        return np.where((self.saturated != 0) & (gap > 0), gap, 0.0) / np.asarray(sig)[..., None]

    @property
    def n_unknowns(self) -> int:
        return 3 + int(self.fit_heading) + (3 if self.B_b is None else 0)

    def unpack(self, x: np.ndarray):
        """``(p, dpsi, B_b)`` from a parameter vector (dpsi 0 and B_b fixed when not fitted)."""
        dpsi = x[3] if self.fit_heading else 0.0
        B_b = x[3 + int(self.fit_heading):] if self.B_b is None else self.B_b
        return x[:3], dpsi, B_b

    def relative_rotation(self, dpsi):
        """``R_bt`` for relative heading(s) dpsi [rad]: ``R_ref_b^T Rz(dpsi) R_ref_t``, (..., 3, 3)."""
        dpsi = np.asarray(dpsi, dtype=float)
        c, s = np.cos(dpsi), np.sin(dpsi)
        Rz = np.zeros(dpsi.shape + (3, 3))
        Rz[..., 0, 0], Rz[..., 0, 1], Rz[..., 1, 0], Rz[..., 1, 1], Rz[..., 2, 2] = c, -s, s, c, 1.0
        return self.R_ref_b.T @ Rz @ self.R_ref_t

    def heading_axis(self) -> np.ndarray:
        """Axis (frame t) of the right perturbation of R_bt that dpsi makes: ``R_ref_t^T e_z``."""
        return self.R_ref_t.T @ _EZ

    def predict(self, p, dpsi, B_b):
        """Readings, their earth-field part and per-axis model sigma, (..., L, 3), (..., L, 3), (..., L)."""
        eye = np.eye(3)
        y = magnetometer_model(p, self.relative_rotation(dpsi), eye, B_b, self.params)
        earth = earth_field_reading(eye, B_b, self.params)
        sig = magnetometer_sigma(earth, y - earth, self.noise, self.unit_per_uT)
        if self.orientation_sigma:
            sig = np.sqrt(sig**2 + (self.orientation_sigma * np.linalg.norm(y - earth, axis=-1)) ** 2)
        return y, earth, sig


@dataclass
class FitResult:
    """Solution of a :class:`PoseFit`.

    Attributes
    ----------
    p_tb : (3,) array, m
    R_bt : (3, 3) array
    B_b : (3,) array
    cost : float
        Weighted residual sum of squares (chi-square with ``dof`` degrees of freedom if consistent).
    cost_without_magnet : float
        The same for the best explanation by the earth field alone.
    dof : int
    cov_pose : (6, 6) array
        Covariance of ``(p_tb, dtheta_bt)`` (before the floors of :func:`pose_covariance`).
    magnet_field : float
        Predicted magnet field at the nearest magnetometer, unit of /mag.
    pose_per_calibration : (6, 12 L + 4) array
        ``d (p_tb, dtheta_bt)_fit / d c``: how the solution moves with an error
        of the calibration the fit assumes, ``c`` = the maps ``A_l`` (row-major,
        magnetometer by magnetometer) and the moment scale, in the order of the
        filter's calibration states (:func:`calibration_sensitivity`).
    alternatives : list of Candidate
        Other poses the sample does not rule out (:func:`_alternatives`):
        distinct local minima whose cost is within
        ``InitOptions.acquisition_prune_margin`` of this one's, and, when the
        fit is loose, points of its profile along its least determined
        direction. Empty when the fit is unambiguous (and for a sample with
        clipped axes, the magnet close to the board).
    """

    p_tb: np.ndarray
    R_bt: np.ndarray
    B_b: np.ndarray
    cost: float
    cost_without_magnet: float
    dof: int
    cov_pose: np.ndarray
    magnet_field: float
    pose_per_calibration: np.ndarray | None = None
    alternatives: list = field(default_factory=list)

    def found(self, options: "InitOptions") -> bool:
        """Whether the magnet shows clearly and the fit is good enough to trust."""
        return bool(self.cost_without_magnet - self.cost >= options.min_detection
                    and self.cost <= chdtri(max(self.dof, 1), 1.0 - options.fit_quantile))


def _solve_field_linear(fit: PoseFit, magnet_part: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Weighted least-squares earth field in b given the magnet's part, (..., 3).

    ``y_l - magnet_l = M_l B_b`` with ``M_l = A_l R_bl^T``; rows of invalid axes get zero weight.
    """
    M = fit.params.calibration @ np.swapaxes(fit.params.mag_rotation, -1, -2)    # (L, 3, 3)
    w = weight * fit.valid                                                        # (..., L, 3)
    resid = np.where(fit.valid, fit.y, 0.0) - magnet_part
    A = np.einsum("...li,lij,lik->...jk", w, M, M)
    b = np.einsum("...li,lij,...li->...j", w, M, resid)
    return np.linalg.solve(A + 1e-12 * np.eye(3), b[..., None])[..., 0]


def _grid(fit: PoseFit, options: InitOptions):
    """Candidate (p, dpsi) pairs: 26 directions at several radii around the magnetometers, times headings."""
    d = np.array([[i, j, k] for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) != (0, 0, 0)], float)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    centre = fit.params.mag_position.mean(axis=0)
    pos = (centre + np.asarray(options.radii)[:, None, None] * d).reshape(-1, 3)
    n_psi = options.n_headings if fit.fit_heading else 1
    psi = np.arange(n_psi) * (2 * np.pi / n_psi)
    P, S = np.meshgrid(np.arange(len(pos)), np.arange(len(psi)), indexing="ij")
    return pos[P.ravel()], psi[S.ravel()]


def _screen(fit: PoseFit, options: InitOptions):
    """Weighted costs of all grid candidates (earth field solved for each if free); best first.

    Returns the candidates' parameter vectors (n, n_unknowns) sorted by cost.
    """
    p, psi = _grid(fit, options)
    eye = np.eye(3)
    magnet = magnetometer_model(p, fit.relative_rotation(psi), eye, np.zeros(3), fit.params)   # (n, L, 3)
    # Weights with the magnet part as predicted: a fair ranking across distances.
    B0 = earth_field_b(np.where(fit.valid, fit.y, np.nan), fit.params) if fit.B_b is None else fit.B_b
    B0 = np.where(np.isfinite(B0), B0, 0.0)
    sig = magnetometer_sigma(earth_field_reading(eye, B0, fit.params), magnet, fit.noise, fit.unit_per_uT)
    w = np.broadcast_to((1.0 / sig**2)[..., None], magnet.shape)
    B_b = _solve_field_linear(fit, magnet, w) if fit.B_b is None else np.broadcast_to(fit.B_b, p.shape)
    pred = magnet + earth_field_reading(eye, B_b, fit.params)
    r = np.where(fit.valid, fit.y - pred, 0.0)
    cost = np.sum(w * r * r, axis=(-1, -2))
    if fit.saturated is not None:
        cost = cost + np.sum(fit.censored(pred, sig) ** 2, axis=(-1, -2))
    parts = [p] + ([psi[:, None]] if fit.fit_heading else []) + ([B_b] if fit.B_b is None else [])
    return np.concatenate(parts, axis=1)[np.argsort(cost)]


def _residual(x, fit: PoseFit, weights):
    y, _, sig = fit.predict(*fit.unpack(x))
    r = ((fit.y - y) * weights)[fit.valid]
    if fit.saturated is None:
        return r
    return np.concatenate([r, fit.censored(y, 1.0 / weights[:, 0])[fit.saturated != 0]])


def _jacobian(x, fit: PoseFit, weights):
    p, dpsi, B_b = fit.unpack(x)
    _, jac = magnetometer_model(p, fit.relative_rotation(dpsi), np.eye(3), B_b, fit.params, jacobians=True)
    cols = [jac.p_tb]
    if fit.fit_heading:
        # dR_bt/d dpsi: a right perturbation of R_bt about R_ref_t^T e_z.
        cols.append((jac.theta_bt @ fit.heading_axis())[..., None])
    if fit.B_b is None:
        cols.append(jac.earth_field)
    J = np.concatenate(cols, axis=-1)                                            # (L, 3, n)
    out = -(J * weights[..., None])[fit.valid]
    if fit.saturated is None:
        return out
    y, _, _ = fit.predict(p, dpsi, B_b)
    active = fit.censored(y, 1.0 / weights[:, 0]) > 0
    Jc = np.where(active[..., None], -fit.saturated[..., None] * J * weights[..., None], 0.0)
    return np.concatenate([out, Jc[fit.saturated != 0]])


def _solve(fit: PoseFit, x0: np.ndarray, constraint=None):
    """Least squares from one start, the weights re-evaluated once at the first solution.

    ``constraint`` ``(row, target, sigma)`` appends the residual ``(row @ x - target) / sigma``
    (last in ``sol.fun`` and ``sol.jac``). Returns scipy's result.
    """
    if constraint is None:
        residual, jacobian = _residual, _jacobian
    else:
        row, target, stiff = constraint

        def residual(x, fit, weights):
            return np.concatenate([_residual(x, fit, weights), [(row @ x - target) / stiff]])

        def jacobian(x, fit, weights):
            return np.vstack([_jacobian(x, fit, weights), row / stiff])
    x = x0
    for _ in range(2):
        _, _, sig = fit.predict(*fit.unpack(x))
        weights = np.broadcast_to((1.0 / sig)[:, None], fit.y.shape)
        sol = least_squares(residual, x, jac=jacobian, args=(fit, weights), method="lm", max_nfev=60)
        x = sol.x
    return sol


def _refine(fit: PoseFit, x0: np.ndarray):
    """Least squares from one start (:func:`_solve`).

    Returns the solution, its weighted cost and its covariance (the inverse
    Gauss-Newton information; huge along directions the data leave free).
    """
    sol = _solve(fit, x0)
    J = sol.jac
    return sol.x, 2.0 * sol.cost, np.linalg.pinv(J.T @ J, rcond=1e-12)


def solve_pose_fit(fit: PoseFit, options: InitOptions | None = None) -> FitResult | None:
    """Multi-start least-squares solution of a :class:`PoseFit`.

    The grid candidates are ranked by a vectorised evaluation; the best
    ``options.n_starts`` distinct ones are refined and the lowest cost wins.

    Returns
    -------
    FitResult or None
        None when there are fewer valid axes than unknowns.
    """
    options = options or InitOptions()
    n_obs = int(np.count_nonzero(fit.valid))
    if n_obs < fit.n_unknowns:
        return None
    candidates = _screen(fit, options)
    refined = []
    chosen = []
    for x0 in candidates:
        p0, psi0, _ = fit.unpack(x0)
        # Distinct starts only: skip candidates next to one already refined.
        if any(np.linalg.norm(p0 - q) < 0.05 and abs(np.angle(np.exp(1j * (psi0 - s)))) < 0.5 for q, s in chosen):
            continue
        chosen.append((p0, psi0))
        refined.append(_refine(fit, x0))
        if len(chosen) >= options.n_starts:
            break
    refined.sort(key=lambda r: r[1])
    # A dipole's field is even in the distance vector: the best fit mirrored through the magnetometers'
    # centre explains the sample nearly as well when the magnet is far compared with the board's size.
    x_m = refined[0][0].copy()
    x_m[:3] = 2.0 * fit.params.mag_position.mean(axis=0) - x_m[:3]
    refined.append(_refine(fit, x_m))
    refined.sort(key=lambda r: r[1])
    x, cost, cov = refined[0]
    p, dpsi, B_b = fit.unpack(x)
    y, earth, _ = fit.predict(p, dpsi, B_b)
    G = _pose_map(fit)
    return FitResult(p_tb=p.copy(), R_bt=fit.relative_rotation(dpsi), B_b=np.array(B_b, dtype=float),
                     cost=float(cost), cost_without_magnet=_cost_without_magnet(fit),
                     dof=n_obs - fit.n_unknowns, cov_pose=G @ cov @ G.T,
                     magnet_field=float(np.max(np.linalg.norm((y - earth)[fit.valid.any(axis=1)], axis=-1))),
                     pose_per_calibration=G @ calibration_sensitivity(fit, x, cov),
                     alternatives=_alternatives(fit, options, refined))


def _pose_map(fit: PoseFit) -> np.ndarray:
    """``d (p_tb, dtheta_bt) / d x`` for the fit's parameter vector x, (6, n_unknowns)."""
    G = np.zeros((6, fit.n_unknowns))
    G[:3, :3] = np.eye(3)
    if fit.fit_heading:
        G[3:, 3] = fit.heading_axis()
    return G


def _candidate(fit: PoseFit, options: InitOptions, x: np.ndarray, cost: float, cov: np.ndarray) -> Candidate:
    """The pose of parameter vector ``x`` (covariance ``cov``) as a :class:`Candidate`."""
    p, dpsi, B_b = fit.unpack(x)
    G = _pose_map(fit)
    return Candidate(p.copy(), fit.relative_rotation(dpsi), float(cost), pose_covariance(G @ cov @ G.T, options),
                     None if fit.B_b is not None else np.array(B_b, dtype=float),
                     G @ calibration_sensitivity(fit, x, cov))


def _fit_cost(fit: PoseFit, x: np.ndarray) -> float:
    """Weighted residual sum of squares at ``x``, the weights evaluated there."""
    _, _, sig = fit.predict(*fit.unpack(x))
    r = _residual(x, fit, np.broadcast_to((1.0 / sig)[:, None], fit.y.shape))
    return float(r @ r)


def _alternatives(fit: PoseFit, options: InitOptions, refined: list) -> list[Candidate]:
    """The poses besides the best that one sample does not rule out (:attr:`FitResult.alternatives`).

    Two kinds, both within ``acquisition_prune_margin`` of the best cost (the
    bank's own margin, so that none is dropped on its first sample):

    - the other local minima the multi-start refinement found, more than
      ``acquisition_cluster_radius`` (or 20 deg of relative heading) from the
      best and from each other;
    - when the best fit's position is loose (its largest 1-sigma above
      ``acquisition_cluster_radius``, e.g. a far magnet, where the dipole's
      field leaves a long valley of nearly equal cost that a Gaussian about
      the minimum describes badly): the profile along that direction, at
      ``acquisition_profile`` sigmas (the position's component along it held,
      the other unknowns fitted again), each with a quarter of the fit's
      variance along it (a Gaussian sum).

    ``refined`` is the refinement's ``(x, cost, cov)``, best first. The result is
    empty for a sample with clipped axes: the magnet is then close to the board, where one
    sample is not ambiguous, and the dipole model's error near the magnet makes
    the clipped axes' one-sided costs no measure of how well a pose explains them.
    """
    if fit.saturated is not None and np.any(fit.saturated):
        return []
    x0, cost0, cov0 = refined[0]
    limit = cost0 + options.acquisition_prune_margin
    out, kept = [], [fit.unpack(x0)[:2]]
    for x, cost, cov in refined[1:]:
        p, psi, _ = fit.unpack(x)
        same = any(np.linalg.norm(p - q) <= options.acquisition_cluster_radius
                   and abs(np.angle(np.exp(1j * (psi - s)))) <= np.deg2rad(20.0) for q, s in kept)
        if cost <= limit and not same:
            kept.append((p, psi))
            out.append(_candidate(fit, options, x, cost, cov))
    w, V = np.linalg.eigh(0.5 * (cov0[:3, :3] + cov0[:3, :3].T))
    sigma = float(np.sqrt(max(w[-1], 0.0)))
    if options.acquisition_profile and sigma > options.acquisition_cluster_radius:
        v = V[:, -1]
        g = cov0[:, :3] @ v / sigma                     # d x / d (position along v), per sigma
        for a in options.acquisition_profile:
            x, cost, cov = _refine_along(fit, x0 + a * g, v, float(v @ x0[:3]) + a * sigma, sigma / 2)
            if cost <= limit:
                out.append(_candidate(fit, options, x, cost, cov))
    return sorted(out, key=lambda c: c.cost)


def _refine_along(fit: PoseFit, x0: np.ndarray, v: np.ndarray, target: float, sigma: float):
    """Least squares with the position's component along ``v`` held at ``target`` [m] (a profile point).

    Returns the solution, the sample's weighted cost there (without the
    constraint) and the covariance of a component of width ``sigma`` [m]
    along ``v``: the data's information plus ``v v^T / sigma^2``.
    """
    row = np.concatenate([v, np.zeros(x0.size - 3)])
    sol = _solve(fit, x0, (row, target, 1e-4))           # held to 0.1 mm while solving
    J = sol.jac[:-1]
    info = J.T @ J + np.outer(row, row) / sigma**2
    return sol.x, _fit_cost(fit, sol.x), np.linalg.pinv(info, rcond=1e-12)


def calibration_sensitivity(fit: PoseFit, x: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """How a fit's solution moves with an error of the calibration it assumes, (n_unknowns, 12 L + 4).

    The fit takes the setup's maps ``A_l``, moment scale, magnet offset and
    magnetometer positions as exact; their error ``dc`` moves the weighted least-squares solution by
    ``(J^T J)^-1 J^T J_c dc`` (``J``, ``J_c`` the weighted Jacobians of the
    readings w.r.t. the unknowns and the calibration,
    :func:`fgtrack.models.magnetic.magnetometer_model`). A filter started
    from the fit carries this as the pose's covariance with its calibration
    states, so that what it learns of the calibration corrects the pose.

    Parameters
    ----------
    fit : PoseFit
    x : (n_unknowns,) array
        The solution.
    cov : (n_unknowns, n_unknowns) array
        Its covariance ``(J^T J)^-1`` (a pseudo-inverse where the data leave a direction free).

    Returns
    -------
    (n_unknowns, 12 L + 4) array
        Columns laid out as the filter's calibration block (:mod:`fgtrack.ekf.layout`):
        ``A_l[i, j]`` at ``9 l + 3 i + j``, the moment scale at ``9 L``, the magnet offset
        p^t_m at ``9 L + 1 + i``, magnetometer l's position at ``9 L + 4 + 3 l + i``; units of
        the unknowns (m, rad, unit of /mag) per unit of the calibration entry (1, m).
    """
    p, dpsi, B_b = fit.unpack(x)
    _, _, sig = fit.predict(p, dpsi, B_b)
    weights = np.broadcast_to((1.0 / sig)[:, None], fit.y.shape)
    _, jac = magnetometer_model(p, fit.relative_rotation(dpsi), np.eye(3), B_b, fit.params, jacobians=True)
    L = fit.params.n_mag
    J_c = np.zeros((L, 3, 12 * L + 4))
    for l in range(L):
        J_c[l, :, 9 * l:9 * l + 9] = jac.calibration[l]
        J_c[l, :, 9 * L + 4 + 3 * l:9 * L + 7 + 3 * l] = jac.mag_position[l]
    J_c[:, :, 9 * L] = jac.moment_scale[..., 0]
    J_c[:, :, 9 * L + 1:9 * L + 4] = jac.magnet_position
    J_c = (J_c * weights[..., None])[fit.valid]
    J_x = -_jacobian(x, fit, weights)[: J_c.shape[0]]           # d y / d x, weighted (censored rows left out)
    return cov @ J_x.T @ J_c


def _cost_without_magnet(fit: PoseFit) -> float:
    """Weighted residual sum of squares of the readings explained by the earth field alone."""
    eye = np.eye(3)
    B0 = fit.B_b
    if B0 is None:
        B0 = earth_field_b(np.where(fit.valid, fit.y, np.nan), fit.params)
        B0 = np.where(np.isfinite(B0), B0, 0.0)
    zero = np.zeros(fit.y.shape)
    sig = magnetometer_sigma(earth_field_reading(eye, B0, fit.params), zero, fit.noise, fit.unit_per_uT)
    w = np.broadcast_to((1.0 / sig**2)[:, None], fit.y.shape)
    B_b = _solve_field_linear(fit, zero, w) if fit.B_b is None else fit.B_b
    pred = earth_field_reading(eye, B_b, fit.params)
    r = np.where(fit.valid, fit.y - pred, 0.0)
    return float(np.sum(w * r * r) + np.sum(fit.censored(pred, sig) ** 2))


def pose_covariance(cov: np.ndarray, options: InitOptions) -> np.ndarray:
    """Covariance of (p_tb, dtheta_bt) for the filter from a fit's covariance.

    Floors cover the inclinations (biased accelerometers) and model errors; a
    ceiling keeps directions the fit left free from becoming meaningless.
    """
    c = cov.copy()
    c[:3, :3] += options.sigma_position_found**2 * np.eye(3)
    c[3:, 3:] += options.sigma_angle**2 * np.eye(3)
    w, V = np.linalg.eigh(0.5 * (c + c.T))
    cap = max(options.sigma_position_lost, options.sigma_relative_heading_lost) ** 2
    return (V * np.minimum(w, cap)) @ V.T


def initial_state(acc_b, acc_t, mag, params: MagneticParams, noise: NoiseParameters, unit_per_uT: float,
                  mag_valid=None, still: bool = True, options: InitOptions | None = None,
                  saturated=None, limit: float = np.inf) -> InitialState:
    """Initial state from the first samples of a recording.

    Parameters
    ----------
    acc_b, acc_t : (n, 3) arrays, m/s^2
        First accelerometer samples of base and target (NaN rows allowed).
    mag : (n, L, 3) array, unit of /mag
        First magnetometer samples.
    params : MagneticParams
    noise : NoiseParameters
    unit_per_uT : float
        1 for readings in uT, ``1 / earth_field_uT`` for normalized ones.
    mag_valid : (n, L, 3) bool array, optional
        Usable axes (finite, unsaturated); default: finite.
    still : bool
        Whether both units start at rest (sets the velocity's initial sigma).
    options : InitOptions, optional
    saturated : (L, 3) array of -1, 0, +1, optional
        Axes saturated (at ``+-limit``) in the first samples, see :class:`PoseFit`.
    limit : float
        Saturation limit, unit of /mag.

    Returns
    -------
    InitialState
    """
    options = options or InitOptions()
    fb, ft = mean_readings(acc_b), mean_readings(acc_t)
    R_tilt_b = tilt_rotation(fb) if np.all(np.isfinite(fb)) else np.eye(3)
    R_tilt_t = tilt_rotation(ft) if np.all(np.isfinite(ft)) else np.eye(3)
    if mag_valid is None:
        mag_valid = np.isfinite(mag)
    y = mean_readings(np.where(mag_valid, mag, np.nan))
    valid = np.isfinite(y)
    y = np.where(valid, y, 0.0)
    sigma_v = options.sigma_velocity_still if still else options.sigma_velocity_moving
    fit = PoseFit(y, valid, R_tilt_b, R_tilt_t, params, noise, unit_per_uT, orientation_sigma=options.sigma_angle,
                  saturated=None if saturated is None or not np.any(saturated) else saturated, limit=limit)
    # 7 unknowns: only with >= 3 magnetometers is there a margin to tell a bad fit.
    res = solve_pose_fit(fit, options) if np.count_nonzero(valid) >= 8 else None
    if res is not None and res.found(options):
        R_gb, B_g = heading_from_field(R_tilt_b, res.B_b)
        return InitialState(res.p_tb, np.zeros(3), res.R_bt, R_gb, B_g, True, res.cost,
                            pose_covariance(res.cov_pose, options), sigma_v, options.sigma_earth_field,
                            options.sigma_angle**2 * np.eye(3), res.pose_per_calibration, res.alternatives)
    # The paper's start: zero position, large covariance; hand heading aligned with the trunk.
    use = np.all(valid, axis=1)
    B_b = earth_field_b(y, params, use) if use.any() else earth_field_b_axes(np.where(valid, y, np.nan), params)
    if not np.all(np.isfinite(B_b)):
        # With no usable magnetometer the heading is arbitrary: field along the trunk's horizontal x.
        B_b = R_tilt_b.T @ np.array([1.0, 0.0, 0.0])
    R_gb, B_g = heading_from_field(R_tilt_b, B_b)
    cov = np.diag([options.sigma_position_lost**2] * 3 + [options.sigma_relative_heading_lost**2] * 3)
    sigma_B, cov_gb = options.sigma_earth_field, options.sigma_angle**2 * np.eye(3)
    if np.count_nonzero(use) < 3:
        sigma_B = options.sigma_earth_field_unseen
        # A field direction wrong by sigma_B turns the heading by about sigma_B / cos(dip).
        up = R_gb.T @ _EZ
        sigma_yaw = min(sigma_B * np.linalg.norm(B_g) / max(B_g[0], 1e-3 * np.linalg.norm(B_g)), np.pi)
        cov_gb = cov_gb + (sigma_yaw**2 - options.sigma_angle**2) * np.outer(up, up)
    return InitialState(np.zeros(3), np.zeros(3), R_tilt_b.T @ R_tilt_t, R_gb, B_g, False,
                        np.nan if res is None else res.cost, cov, sigma_v, sigma_B, cov_gb)


@dataclass
class Candidate:
    """One pose that explains a single sample (a hypothesis of :mod:`fgtrack.acquisition`).

    Attributes
    ----------
    p_tb : (3,) array, m
    R_bt : (3, 3) array
    cost : float
        Weighted residual sum of squares of the sample.
    cov_pose : (6, 6) array
        Covariance of ``(p_tb, dtheta_bt)`` given the heading's spread
        (:func:`pose_candidates`), floors of :func:`pose_covariance` applied.
    B_b : (3,) array or None, unit of /mag
        The earth field in frame b that goes with the pose, where the fit
        solved for it (None: the filter's).
    pose_per_calibration : (6, 12 L + 4) array or None
        As :attr:`FitResult.pose_per_calibration`, where known.
    """

    p_tb: np.ndarray
    R_bt: np.ndarray
    cost: float
    cov_pose: np.ndarray
    B_b: np.ndarray | None = None
    pose_per_calibration: np.ndarray | None = None


def pose_candidates(fit: PoseFit, options: InitOptions | None = None, n_headings: int = 12,
                    max_cost: float | None = None, inside=None, cov_B_b=None) -> list[Candidate]:
    """All distinct poses that explain one sample when the sample alone cannot tell them apart.

    With fewer readings than unknowns (one magnetometer: 3 axes for the
    position and the relative heading) the solutions of a :class:`PoseFit`
    form a family. It is sampled at ``n_headings`` relative headings: for each,
    the position-only fit is solved from the best starts of the grid, and
    every distinct local solution that explains the sample (cost below
    ``max_cost``) is kept. Each candidate's covariance is the fit's with a
    prior on the heading of half the spacing (the true heading lies between
    two samples) and a weak one on the position, so that the position spreads
    along the family as the heading does.

    Parameters
    ----------
    fit : PoseFit
        With ``B_b`` given (the earth field is not fitted); ``fit_heading`` is ignored.
    options : InitOptions, optional
        ``radii``, ``acquisition_starts`` and the covariance floors.
    n_headings : int
    max_cost : float, optional
        Default: the 0.999 chi-square quantile of the number of valid axes.
    inside : callable, optional
        ``inside(p) -> bool``; candidates outside are dropped (the measurement volume).
    cov_B_b : (3, 3) array, optional
        Covariance of ``fit.B_b`` (unit of /mag squared): its error moves the
        position that explains the reading, so it enters each candidate's
        covariance (the fitted earth field's prior).

    Returns
    -------
    list of Candidate, lowest cost first (empty if none explains the sample).
    """
    options = options or InitOptions()
    n_obs = int(np.count_nonzero(fit.valid))
    if fit.B_b is None or n_obs < 3:
        return []
    if max_cost is None:
        max_cost = float(chdtri(n_obs, 1.0 - 0.999))
    spacing = 2 * np.pi / n_headings
    out = []
    for psi in np.arange(n_headings) * spacing:
        f = PoseFit(fit.y, fit.valid, fit.R_ref_b, rot_z(psi) @ fit.R_ref_t, fit.params, fit.noise,
                    fit.unit_per_uT, fit_heading=False, B_b=fit.B_b, orientation_sigma=fit.orientation_sigma,
                    saturated=fit.saturated, limit=fit.limit)
        starts = _screen(f, options)
        chosen = []
        for x0 in starts:
            if any(np.linalg.norm(x0[:3] - q) < 0.05 for q in chosen):
                continue
            chosen.append(x0[:3])
            x, cost, _ = _refine(f, x0)
            if cost <= max_cost and (inside is None or inside(x[:3])) \
                    and not any(np.linalg.norm(x[:3] - c.p_tb) < 0.01 and np.allclose(f.R_ref_t, c_ref)
                                for c, c_ref in out):
                out.append((_with_heading_prior(f, x[:3], spacing / 2, options, cost, cov_B_b), f.R_ref_t))
            if len(chosen) >= options.acquisition_starts:
                break
    return sorted((c for c, _ in out), key=lambda c: c.cost)


def _with_heading_prior(f: PoseFit, p: np.ndarray, sigma_heading: float, options: InitOptions,
                        cost: float, cov_B_b=None) -> Candidate:
    """A :class:`Candidate` at position ``p`` of the fixed-heading fit ``f``, its covariance with the heading
    (and, given ``cov_B_b``, the earth field) free under their priors."""
    free_B = cov_B_b is not None
    f4 = PoseFit(f.y, f.valid, f.R_ref_b, f.R_ref_t, f.params, f.noise, f.unit_per_uT, fit_heading=True,
                 B_b=None if free_B else f.B_b, orientation_sigma=f.orientation_sigma)
    x4 = np.concatenate([p, [0.0]] + ([f.B_b] if free_B else []))
    _, _, sig = f4.predict(p, 0.0, f.B_b)
    weights = np.broadcast_to((1.0 / sig)[:, None], f.y.shape)
    J = -_jacobian(x4, f4, weights)
    prior = np.zeros((x4.size, x4.size))
    prior[:4, :4] = np.diag([1.0 / options.sigma_position_lost**2] * 3 + [1.0 / sigma_heading**2])
    if free_B:
        prior[4:, 4:] = np.linalg.inv(cov_B_b)
    cov4 = np.linalg.inv(J.T @ J + prior)[:4, :4]
    G = np.zeros((6, 4))
    G[:3, :3] = np.eye(3)
    G[3:, 3] = f4.heading_axis()
    return Candidate(p.copy(), f4.relative_rotation(0.0), float(cost), pose_covariance(G @ cov4 @ G.T, options))
