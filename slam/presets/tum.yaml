# Preset "tum": TUM RGB-D (Kinect v1 / Xtion, motion-capture ground truth).
# Values from the paper's and the authors' code's per-dataset settings (shared/PAPER.md).
tracking:
  # lambda_d: structured-light depth is noisy (sigma grows with z^2) and has holes, so colour
  # leads and depth weighs as much (authors' code: 1 for TUM).
  depth_weight: 1.0
  # learning rates of the pose: TUM's hand-held motion is faster and shakier than the rendered
  # datasets', so the authors' code takes larger steps (0.003 / 0.0015 vs 0.0025 / 0.001). Adam's rates:
  # the default tracker takes Newton's steps, which have none, on frames of 160x120 and below.
  lr_rotation: 0.003
  lr_translation: 0.0015
loop:
  # epsilon_t (m): the depth error of a true revisit on Kinect depth is centimetres, not
  # millimetres (authors' code: 0.045 m for TUM and ScanNet).
  tracking_error: 0.045
