"""Foot-mounted inertial navigation: strapdown, error-state Kalman filter, stance detection.

`common.ins.filter` is the entry point (NavParams, Navigator for streams, navigate for arrays);
`common.ins.kernel` holds the compiled arithmetic; `common.ins.detectors` the stance statistics
over whole arrays; `common.ins.evaluation` accuracy figures against truth.
"""
