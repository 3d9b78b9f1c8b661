"""Locating the magnet over a window of samples: a bank of filters and a sequential likelihood test.

With too few magnetometer axes for the unknowns of one sample (one
magnetometer: 3 readings for the position and the hand's heading about the
vertical) every sample is explained by a whole family of poses
(:func:`fgtrack.initialization.pose_candidates`). With more magnetometers
one sample can still be ambiguous: a far or weak magnet's field is nearly
the same over the board, so the fit leaves a long valley of nearly equal
cost, and the dipole's mirror image through the board explains it nearly
as well (:attr:`fgtrack.initialization.FitResult.alternatives`).
What singles out the true pose is the motion over the following samples:
the gyroscopes carry both orientations and the accelerometers (with the
relative-acceleration model and the zero-velocity updates) the position,
and only the true pose keeps predicting the magnetometers' readings as the
hand moves and turns.

With one magnetometer the filter has no fix until the bank decides. With
two or more it takes the best fit at once and runs it as one hypothesis of
the bank among its alternatives (``InitOptions.ambiguous_fit_bank``): only
an alternative that explains the window clearly better replaces it. If the
fit is refuted meanwhile (its calibration restarted,
:func:`fgtrack.ekf.recovery.restart_calibration`) the bank goes with it and the
magnet is located afresh.

So the filter spawns one copy of itself per candidate and runs them all on
the samples that follow -- the windowed fit with IMU-propagated orientations
and positions, done recursively -- and scores each by the sum of its
magnetometer innovations' normalised squares (capped, so that one outlier
does not decide). Copies whose score exceeds the best by ``prune_margin``
(a likelihood ratio of ``exp(-prune_margin / 2)``) are dropped. The filter
adopts the best copy when every survivor agrees with it on the position
(within ``cluster_radius``) after at least ``window_min_s``, provided its
innovations are consistent; at ``window_max_s`` an undecided bank is dropped
and tried again later (the motion so far did not tell the candidates apart,
e.g. a hand held still relative to the trunk). The test is causal: the copy
adopted at sample k has seen the data up to k only.

The bank works on :class:`fgtrack.ekf.ErrorStateEkf` objects through their
public API (``clone``, ``restart_counters``, ``reset_pose``,
``restart_earth_field``, ``propagate``, ``update``, the state's properties);
this module does not import the filter.
"""

from __future__ import annotations

import numpy as np

from fgtrack.ekf.layout import B_G, TH_GB
from fgtrack.ekf.state import F_HOLD_CAL
from fgtrack.initialization import Candidate, PoseFit, pose_candidates
from fgtrack.models.magnetic import earth_field_reading
from fgtrack.models.noise import magnetometer_sigma
from fgtrack.rotations import skew


_FOREVER = np.iinfo(np.int64).max // 2


class HypothesisBank:
    """Copies of a filter started from candidate poses at sample ``k0``, and their scores.

    Parameters
    ----------
    main : ErrorStateEkf
        The filter at sample ``k0`` (after its time update).
    k0 : int
    candidates : list of Candidate
    keep_main : bool
        Also run the filter's own state (unchanged) as a hypothesis.
    """

    def __init__(self, main, k0: int, candidates: list[Candidate], keep_main: bool = False):
        self.k0 = k0
        self.t0 = float(main.inputs.time[k0])
        self.options = main.options.init
        self.hyps = [spawn(main, c) for c in candidates]
        if keep_main:
            self.hyps.append(spawn(main, None))
        self.main_copy = len(self.hyps) - 1 if keep_main else -1
        main.n_banks += 1
        n = len(self.hyps)
        self.score = np.zeros(n)
        self.n_scored = np.zeros(n, dtype=int)
        self.alive = np.ones(n, dtype=bool)

    def step(self, k: int):
        """Run every live copy through sample k; return the copy to adopt, False to give up, or None."""
        o = self.options
        for i in np.flatnonzero(self.alive):
            h = self.hyps[i]
            if k > self.k0:
                h.propagate(k)
            h.update(k)
            d2 = h.mag_nis
            present = np.isfinite(d2)
            if present.any():
                self.score[i] += float(np.minimum(d2[present], o.acquisition_nis_cap).sum())
                self.n_scored[i] += 1
        alive = np.flatnonzero(self.alive)
        best = alive[np.argmin(self.score[alive])]
        self.alive &= self.score <= self.score[best] + o.acquisition_prune_margin
        elapsed = float(self.hyps[best].inputs.time[k]) - self.t0
        if elapsed < o.acquisition_window_min_s:
            return None
        p_best = self.hyps[best].p
        spread = max(float(np.linalg.norm(self.hyps[i].p - p_best)) for i in np.flatnonzero(self.alive))
        consistent = self.score[best] <= o.acquisition_nis_mean * 3 * self.hyps[best].L * max(self.n_scored[best], 1)
        if spread <= o.acquisition_cluster_radius:
            return self.hyps[best] if consistent else False
        if elapsed >= o.acquisition_window_max_s:
            return False
        return None


def spawn(main, candidate: Candidate | None):
    """A copy of the filter that shares its (read-only) inputs, restarted at ``candidate``'s pose.

    ``candidate`` None keeps the filter's own pose and covariance.
    """
    h = main.clone()
    h.restart_counters()
    floor = earth_field_floor(main)
    if floor:
        # The copies must be free to correct the earth field (and the heading it sets) they inherit.
        P, B_g = h.P, main.B_g
        for i in (B_G.start, B_G.stop - 1):            # not the gauge (y)
            P[i, i] = max(P[i, i], floor**2)
        up = main.R_gb.T @ np.array([0.0, 0.0, 1.0])
        yaw = up @ P[TH_GB, TH_GB] @ up
        P[TH_GB, TH_GB] += max(0.0, (floor / max(abs(B_g[0]), floor)) ** 2 - yaw) * np.outer(up, up)
    h.last_attempt = _FOREVER                         # a copy never starts a bank or a re-acquisition
    h.model = h.model._replace(cal_limit=np.inf)      # nor restarts its calibration: the bank's score judges it
    h.lost = False
    if candidate is not None and main.options.init.acquisition_hold_calibration:
        # A candidate's calibration is held at the filter's (consider states) until it is adopted:
        # a wrong candidate must not be made to fit by the maps.
        h.state.flags[F_HOLD_CAL] = _FOREVER
    if candidate is not None:
        if candidate.B_b is not None:
            h.restart_earth_field(candidate.B_b)
        h.reset_pose(candidate.p_tb, candidate.R_bt, candidate.cov_pose, candidate.pose_per_calibration)
    return h


def magnet_stands_out(main, fit: PoseFit) -> bool:
    """Whether sample's reading minus the filter's earth field is clearly more than that field's uncertainty.

    The candidates are the poses that explain what the reading leaves after
    the earth field; that rest is the magnet's only if it is well above the
    earth field's own error (``acquisition_snr`` times its 1-sigma, in the
    reading's worst direction, with the sensor's noise). Before the filter
    has seen the earth field alone (the magnet in reach from the start) it is not.
    """
    o = main.options.init
    eye = np.eye(3)
    earth = earth_field_reading(eye, fit.B_b, fit.params)
    rest = np.where(fit.valid, fit.y - earth, 0.0)
    var_B = np.linalg.eigvalsh(earth_field_cov_b(main))[-1]
    sig = magnetometer_sigma(earth, np.zeros_like(earth), fit.noise, fit.unit_per_uT)
    return bool(np.max(np.linalg.norm(rest, axis=-1) / np.sqrt(var_B + sig**2)) >= o.acquisition_snr)


def earth_field_floor(main) -> float:
    """1-sigma [unit of /mag] below which the filter's earth field is not trusted, 0 if none.

    A filter without a fix on the magnet learns the earth field from the
    readings in which the magnet does not show. With one magnetometer that
    test is on the reading's norm, which a field perpendicular to the earth's
    hardly changes: the magnet's weak field then leaks into the estimate as a
    slowly varying error that averaging does not remove, so the filter's own
    covariance (which assumes white errors) is too small.
    """
    if not main.lost or main.L > 1:
        return 0.0
    return main.options.init.acquisition_earth_floor * float(np.linalg.norm(main.B_g))


def earth_field_cov_b(main, floor: float = 0.0) -> np.ndarray:
    """Covariance (3, 3) of the filter's earth field in frame b, ``R_gb^T B_g``: B_g's and the heading's,
    at least ``floor`` squared in every direction."""
    B_b = main.earth_field_b()
    S = skew(B_b)                      # d B_b / d dtheta_gb = [B_b]x (right perturbation)
    C = main.R_gb.T @ main.P[B_G, B_G] @ main.R_gb + S @ main.P[TH_GB, TH_GB] @ S.T
    w, V = np.linalg.eigh(0.5 * (C + C.T))
    return (V * np.maximum(w, floor**2 + 1e-12)) @ V.T


def start_bank(main, k: int, fit: PoseFit) -> HypothesisBank | None:
    """A bank from the candidates of sample k's pose fit (None if nothing explains it or the earth field is unknown)."""
    o = main.options.init
    if not magnet_stands_out(main, fit):
        return None
    cands = pose_candidates(fit, o, n_headings=o.acquisition_headings,
                            inside=lambda p: bool(np.all(main.volume.contains(p))), cov_B_b=earth_field_cov_b(main, earth_field_floor(main)))
    cands = cands[: o.acquisition_max_hypotheses]
    if not cands:
        return None
    return HypothesisBank(main, k, cands, keep_main=not main.lost)
