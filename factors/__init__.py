"""GTSAM factors of the fgtrack smoother: thin adapters of :mod:`fgtrack.models`.

The physics lives in :mod:`fgtrack.models`; each factor here only reads its
variables from ``gtsam.Values``, calls the model, and chain-rules the model's
Jacobians into the variables' tangent spaces (Pose3: ``[rotation; translation]``,
right-perturbed, translation in the body frame). Where a C++ factor fits
(priors, zero velocity, between factors) it is used instead: about 50x cheaper.
The many Python factors of one kind (magnetometer, inclination, volume) come
in batches that linearise them all in one vectorised model call and hand gtsam
ready Jacobian factors; each also gives them as ``gtsam.CustomFactor`` s.
This package depends on :mod:`fgtrack.models` and gtsam only (and the rotation
helpers the models use); input checks and file formats stay in the smoother.

- :mod:`factors.keys` -- every variable key, from one place;
- :mod:`factors.relative` -- trunk and hand poses -> relative state, with Jacobians;
- :mod:`factors.magnetometer` -- one factor for all magnetometers of a sample;
- :mod:`factors.inertial` -- gravity inclination, relative accelerometer;
- :mod:`factors.constraints` -- zero velocity, measurement-volume bound;
- :mod:`factors.calibration` -- calibration variables, their priors and initial values.
"""
