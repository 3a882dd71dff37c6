# Preset "synthetic": gslog's own synthetic room (`gslog record synthetic`), the benchmark's data.
tracking:
  # lambda_d: the rendered depth is exact as on Replica (or Kinect-like with --noise kinect, whose
  # sigma(z) is ~1.4 mm at 1 m), so depth is weighted as on Replica.
  depth_weight: 10.0
# loop.tracking_error (epsilon_t) keeps the default 0.045 m, unlike Replica's 0.005: the room may
# carry Kinect-like noise (--noise kinect), and 0.005 m rejected every loop candidate on it.
