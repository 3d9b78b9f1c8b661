"""Causal error-state extended Kalman filter (Kortier et al., section II, Fig. 3).

The state (paper eq. 2) is laid out in :mod:`fgtrack.ekf.layout`: the paper's
eight 3-vectors and, by default, each magnetometer's residual calibration map
and the magnet's moment scale (residual calibration errors of a few tenths of
a percent of the earth field differ between magnetometers; a filter that does
not estimate them reads them as the magnet's field). Gyroscope biases are
estimated as additive errors on nominal values (eq. 4), like every vector state.

**Heading gauge.** Frame g has x along the horizontal earth field, so ``B_g``'s
y component is zero by definition; it is kept exactly zero by giving it zero
initial variance and zero process noise. The trunk heading is then what the
magnetometers' common field says it is.

Each sample k runs, as in Fig. 3: time update from k-1 to k
(:mod:`fgtrack.ekf.propagator`: the strapdown kernel on both samples, the
covariance with F from the models' Jacobians), then one joint measurement
update of everything available at k (:mod:`fgtrack.ekf.updaters`,
:mod:`fgtrack.ekf.correction`) -- MAG (every valid magnetometer axis, each
magnetometer gated by chi-square, inflated after repeated rejections), ACC
(inclination of each unit, noise set by the causal GLRT, or the relative
accelerometer model for the target when both units feel the same
acceleration) and ZUPT (both units still, or the hand outside the measurement
volume) -- and finally the orientation update.

Without a fix on the magnet (it was out of reach at the start, or too few
magnetometers to locate it from one sample) the filter runs on the earth field
alone, holds the position and the calibration (consider states: the readings
hold the magnet's unmodelled field, ``InitOptions.calibration_hold_lost``), and
tries the multi-start pose fit of :mod:`fgtrack.initialization` whenever the
magnet shows; the same fit rescues it when a big error has the gates
rejecting most magnetometers. With fewer than 6 valid axes (one
magnetometer) one sample leaves a family of poses: the filter then runs a
copy of itself from each and adopts the one that keeps explaining the
readings over the following samples (:mod:`fgtrack.acquisition`). With more
magnetometers a fit whose sample leaves other poses open (a runner-up, the
dipole's mirror image, a loose fit's profile) is taken at once and run as
one hypothesis among its alternatives in the same way
(``InitOptions.ambiguous_fit_bank``).
An earth field learned before any fix holds the part of a far magnet's field
that is the same at every magnetometer, so the first fix refits it with the
pose (three or more magnetometers) and restarts the trunk's heading from it.
A calibration state far outside its prior
(``GateOptions.calibration_limit`` prior sigmas) is taken for a wrong fix the
calibration has absorbed: the calibration restarts at its prior and the
magnet is located afresh (:func:`fgtrack.ekf.recovery.restart_calibration`).
A pose taken from a fit (at the start, at a re-acquisition, after a gap)
carries the fit's dependence on the calibration it assumed as covariance
with the calibration states
(:meth:`~fgtrack.ekf.filter.ErrorStateEkf.correlate_pose_with_calibration`),
so that what the filter learns of the maps and the moment later corrects
the pose instead of the two drifting apart.
When the first samples give a fix, for ``InitOptions.calibration_hold_s``
(default 0: not at all) the calibration maps and the moment scale are consider states (a Schmidt update: their uncertainty enters
every gain, their values and variances stay at the prior), so that an error of
the first pose -- a far or weak magnet fits loosely -- is corrected in the pose
and not absorbed by the calibration.

An update that moves the position by more than
``GateOptions.iterate_position`` (2 mm: a loose fix, where the dipole field's
curvature over the step is no longer small against the noise) is iterated:
its rows are linearised again at the updated state, up to
``GateOptions.iterations`` times (an iterated EKF, with the first pass's
gating); in tracking the corrections are smaller and the update is the plain
one.

**The ruler's geometry.** The magnet's offset from the hand IMU and the
magnetometers' positions are taken from the setup; their error is a constant
error of the model, which white model noise cannot describe (the filter
averages it down and claims a position better than the ruler allows).
``EkfOptions.geometry`` puts them in the state, with the setup's sigmas (the
priors of the smoother's geometry calibration): as consider states
(``"consider"``: their uncertainty enters every gain and the covariance, their
values stay the setup's) or estimated (``"estimate"``). Off by default
(``"none"``); the README's limitations give what each does to accuracy and NEES.
Likewise ``EkfOptions.base_acc_bias="consider"`` carries the base
accelerometer's bias, which no update can separate from the trunk's tilt, as
a consider state: the tilt's variance then stays above ``(bias / g)^2``.

**Faults.** A short IMU loss is bridged (:mod:`fgtrack.bridging`) with process
noise growing with its age; beyond ``GapOptions.hold_s`` the held input is no
longer integrated (the relative pose coasts), and after a gap of
``GapOptions.reset_s`` or more the pose is re-determined from the first
samples back (:mod:`fgtrack.ekf.recovery`). A magnetometer failing its gate
while the others agree with the state is flagged as locally disturbed and
kept out; saturated axes are left out of the updates and enter the pose fits
as one-sided constraints.

**Structure.** :mod:`~fgtrack.ekf.options` (grouped options),
:mod:`~fgtrack.ekf.inputs` (input preparation: bridging, flags, noise
measurement), :mod:`~fgtrack.ekf.layout` (named slices of the state),
:mod:`~fgtrack.ekf.state` (the compiled side's constants and state),
:mod:`~fgtrack.ekf.propagator`, :mod:`~fgtrack.ekf.updaters` (one per
measurement type), :mod:`~fgtrack.ekf.correction` (the joint update),
:mod:`~fgtrack.ekf.recovery` (gap reset, re-acquisition),
:mod:`~fgtrack.ekf.filter` (the filter object and its clone / restart API),
:mod:`~fgtrack.ekf.loop` and :mod:`~fgtrack.ekf.run` (the run loop). The
per-sample path is compiled with numba (:mod:`fgtrack.models.jit` says why);
the loop leaves it only for the rare events that need the pose fits.
"""

from fgtrack.ekf.filter import ErrorStateEkf
from fgtrack.ekf.inputs import magnet_visible, prepare_inputs
from fgtrack.ekf.layout import (B_G, BA_T, BG_B, BG_T, N_STATE, P_TB, TH_BT, TH_GB, V_TB, StateLayout,
                                calibration_prior)
from fgtrack.ekf.options import AccelerometerOptions, EkfOptions, GapOptions, GateOptions, RestOptions
from fgtrack.ekf.run import _run, run_ekf
from fgtrack.ekf.state import (ACC_INCLINATION, ACC_NONE, ACC_RELATIVE, MAG_ACCEPTED, MAG_INFLATED, MAG_REJECTED,
                               MAG_UNUSED)

__all__ = ["EkfOptions", "RestOptions", "AccelerometerOptions", "GateOptions", "GapOptions", "run_ekf",
           "ErrorStateEkf", "StateLayout", "calibration_prior", "magnet_visible", "prepare_inputs",
           "P_TB", "V_TB", "TH_BT", "B_G", "BG_T", "BA_T", "TH_GB", "BG_B", "N_STATE",
           "MAG_UNUSED", "MAG_ACCEPTED", "MAG_REJECTED", "MAG_INFLATED", "ACC_NONE", "ACC_INCLINATION",
           "ACC_RELATIVE", "_run"]
