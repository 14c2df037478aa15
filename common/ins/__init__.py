"""Foot-mounted inertial navigation: strapdown, error-state Kalman filter, stance detection.

`common.ins.filter` is the entry point (NavParams, Navigator for streams, navigate for arrays);
`common.ins.kernel` holds the compiled arithmetic (stance detectors, strapdown, updates);
`common.ins.reference` the same filter in plain NumPy; `common.ins.evaluation` accuracy figures.
"""
