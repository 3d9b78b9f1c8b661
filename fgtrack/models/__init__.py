"""Measurement and process models shared by the EKF and the smoother.

Pure functions with analytic Jacobians; they know nothing of either estimator.
Each model has a vectorised numpy form (the smoother, the simulator) and, where
the EKF needs it per sample, a compiled single-sample kernel
(:mod:`fgtrack.models.jit`), tested against central differences and the numpy form. Orientation perturbations are on the right (GTSAM's
convention): ``R <- R Exp(dtheta)``.

- :mod:`fgtrack.models.magnetic` -- earth field + magnet dipole (eq. 7-15);
- :mod:`fgtrack.models.inertial` -- gravity inclination (eq. 16), relative accelerometer (eq. 17);
- :mod:`fgtrack.models.constraints` -- zero velocity (eq. 18), measurement volume;
- :mod:`fgtrack.models.kinematics` -- relative strapdown (eq. 19-22) with rotating-frame terms;
- :mod:`fgtrack.models.stillness` -- the GLRT stillness detector;
- :mod:`fgtrack.models.segment` -- one body segment's IMU and magnetometers: the earth
  field through a calibration map and hard-iron offset, the strapdown velocity
  increment (numba kernels, used by :mod:`fgtrack.orientation`).
"""
