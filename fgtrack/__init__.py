"""fgtrack: hand pose relative to the trunk from IMUs, magnetometers and a permanent magnet.

Public entry points (imported lazily so that ``import fgtrack`` has no side effects
and stays fast):

- :mod:`fgtrack.recording` -- read, validate and write recordings and estimates;
- :mod:`fgtrack.models` -- the measurement and process models shared by both estimators;
- :mod:`fgtrack.simulation` -- the realistic trial simulator;
- :mod:`fgtrack.ekf` -- the causal error-state EKF;
- :mod:`fgtrack.smoother` -- the factor-graph smoother.
"""

__version__ = "0.1.0"

from fgtrack.errors import InputError  # noqa: E402,F401
