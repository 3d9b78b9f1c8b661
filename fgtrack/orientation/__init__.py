"""Global orientation of one body segment (trunk-only recordings): an IMU and L >= 1 rigidly mounted magnetometers.

- :func:`run_orientation_ekf` -- causal error-state EKF (:mod:`fgtrack.orientation.ekf`);
- :func:`run_orientation_smoother` -- offline GTSAM smoother (:mod:`fgtrack.orientation.smoother`);
- :class:`OrientationOptions` -- their shared options (:mod:`fgtrack.orientation.options`).

Both estimate ``q_gb``, the earth field ``B_g`` (dip and norm; ``B_y = 0`` by
the heading gauge), the gyroscope and accelerometer biases and each
magnetometer's hard-iron offset and calibration map, and return an
:class:`fgtrack.types.Estimate` with ``q_gb``, ``cov_q_gb`` and ``earth_field``.
"""

from fgtrack.orientation.options import OrientationOptions, mems_noise


def run_orientation_ekf(rec, options=None):
    """See :func:`fgtrack.orientation.ekf.run_orientation_ekf`."""
    from fgtrack.orientation.ekf import run_orientation_ekf as run

    return run(rec, options)


def run_orientation_smoother(rec, options=None, initial=None, **kwargs):
    """See :func:`fgtrack.orientation.smoother.run_orientation_smoother`."""
    from fgtrack.orientation.smoother import run_orientation_smoother as run

    return run(rec, options, initial, **kwargs)


__all__ = ["OrientationOptions", "mems_noise", "run_orientation_ekf", "run_orientation_smoother"]
