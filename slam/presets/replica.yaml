# Preset "replica": Replica (NICE-SLAM layout), rendered and noise-free RGB-D.
# Values from the paper's and the authors' code's per-dataset settings (shared/PAPER.md).
tracking:
  # lambda_d, the weight of the depth term in the tracking loss: Replica's depth is exact, so it
  # is trusted ten times the colour term (authors' code: 10 Replica, 1 TUM, 5 ScanNet).
  depth_weight: 10.0
loop:
  # epsilon_t, the masked depth L1 error (m) under which a relocalized loop candidate is accepted:
  # on noise-free depth a true revisit renders within millimetres (authors' code: 0.005 m Replica).
  tracking_error: 0.005
