# The fast front end (lsw options, not paper values): an overlay the per-dataset presets inherit after
# their paper preset (`inherit_from: [tum-paper.yaml, fast.yaml]`); `tum-paper`, `replica-paper`, ...
# run the paper's exact settings. Gauss-Newton tracking (lsw.slam.frontend.tracking_gn) on the normal
# equations registration uses, coarse to fine, against the frustum-culled submap, with failure recovery.
tracking:
  method: gn
  cull: true
  recovery: true
  fail_loss_ratio: 3.0     # a frame whose final loss is > 3x the median of the last 10 failed
