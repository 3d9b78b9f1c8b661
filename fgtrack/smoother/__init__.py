"""Offline factor-graph smoother on GTSAM (Kortier et al., section II, as a batch problem).

``run_smoother(recording, options=None, initial=None) -> Estimate`` (method
``"smoother"``). Variables per sample: trunk and hand navigation states in the
global frame g (Pose3 + velocity), linked by ImuFactors preintegrated in
sub-steps between interpolated samples; IMU biases per second (random-walk
between-factors; or per sample with CombinedImuFactor, ``bias_spacing=0``); an
earth field per second (random walk); self-calibration variables of the magnetic
model (:mod:`factors.calibration`). Every magnetometer sample enters through
one factor per sample (by default every sample is a keyframe; with
``keyframe_spacing`` N only every N-th has variables and the samples between
are predicted from their keyframe by the preintegrated IMU data,
:mod:`.problem`). Levenberg-Marquardt is driven from Python (:mod:`.lm`); the
initial guess is the EKF's.

Gauge and observability (what fixes each direction the data leave free)
------------------------------------------------------------------------
- Heading: the format defines g's x axis along the horizontal earth field, so
  B_g.y = 0 by construction: each earth-field knot is a 2-D variable (B_x, B_z).
  (Rotating g about z would otherwise leave every reading unchanged; a tight
  prior on B_y instead would put an information ratio of 1e18 into the
  system, which made the fixed-lag marginalisation indeterminate.)
- Global position: a tight prior on the trunk's first position (1 mm).
  Relative quantities do not depend on it.
- Global tilt and the trunk's drift: rotating g while adding the same
  acceleration to both units leaves all data unchanged, and the double
  integration of a tilt or accelerometer-bias error lets the trunk drift away
  quadratically. A weak seated-trunk prior (trunk position within 0.3 m of its
  start, one prior per second) pins both; GLRT-gated inclination factors add
  tilt information when a unit is still. Tilt and the horizontal trunk
  accelerometer bias remain traded off except through trunk rotation; their
  priors (datasheet turn-on bias) settle the rest.
- Calibration the motion cannot separate (e.g. the magnet offset p^t_m when
  the hand does not rotate relative to the trunk, condition 2; a common gain of
  all magnetometers vs the moment scale) stays at its prior from /setup/sigma
  (defaults :data:`fgtrack.types.DEFAULT_SIGMA`). The moment's direction
  trades off against the hand orientation, so only its scale is estimated.

Faults (issue #6)
-----------------
- Lost IMU rows are bridged (linear or cubic Hermite, whichever has the
  smaller error for that gap length measured on the recording itself) and
  the intervals touching them are preintegrated with the interpolation
  error's covariance added, ``e^2 T`` for a gap of duration T (the error is
  correlated across the gap); across a long gap that is effectively free
  motion, held by continuity and the soft bounds. Stillness, inclination
  and relative-rest factors are never put on a bridged sample.
- Saturated magnetometer axes are left out one by one (a huge sigma on that row).
- Local disturbances: after the uncalibrated stage, a magnetometer whose
  whitened residual stays far above the others' (running median, relative
  test with hysteresis, :mod:`.disturbance`) has those readings left out of the
  calibrated solve, so the trial-wide calibration cannot absorb it; the flags
  are ``Estimate.extra["mag_disturbed"]`` (N, L).

Long recordings are smoothed in overlapping windows (``window``, ``overlap``;
each window its own problem, switched at the middle of the overlap) so memory
stays bounded; ``lag`` selects the fixed-lag mode (:mod:`.fixed_lag`: a sliding
window on the same machinery, each sample's estimate final once given and
depending only on the data up to ``lag`` seconds after it).
"""

from __future__ import annotations

from fgtrack.smoother.options import SmootherOptions
from fgtrack.smoother.run import run_smoother

__all__ = ["SmootherOptions", "run_smoother"]
