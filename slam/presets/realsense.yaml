# Preset "realsense": Intel RealSense recordings (.bag or gslog's live capture).
# No values from the paper (it has no RealSense data): it follows TUM, a comparable consumer
# depth sensor held by hand.
tracking:
  # lambda_d: active-stereo depth is noisy and grows with z^2 like TUM's Kinect, so as TUM.
  depth_weight: 1.0
  # pose learning rates (Adam's, at 320x240 and above by default): hand-held motion as on TUM.
  lr_rotation: 0.003
  lr_translation: 0.0015
loop:
  # epsilon_t (m): a consumer depth sensor, as TUM.
  tracking_error: 0.045
