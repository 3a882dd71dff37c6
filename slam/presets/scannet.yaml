# Preset "scannet": ScanNet (Structure sensor depth, BundleFusion poses as ground truth).
# Values from the paper's and the authors' code's per-dataset settings (shared/PAPER.md).
tracking:
  # lambda_d: depth is noisier than Replica's, less than TUM's (authors' code: 5 for ScanNet).
  depth_weight: 5.0
loop:
  # epsilon_t (m): as TUM, a consumer depth sensor (authors' code: 0.045 m).
  tracking_error: 0.045
