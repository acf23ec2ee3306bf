# A 2-core CPU on real 640x480 RGB-D (TUM-like sensors): the fast front end (tum) working internally at
# 160x120 (run.downscale 4), a keyframe every 5 frames with 30 mapping iterations, fewer new Gaussians
# per keyframe. lsw settings for speed, not paper values.
inherit_from: tum.yaml
run:
  downscale: 4
mapping:
  keyframe_every: 5
  iterations: 30
  new_submap_iterations: 60
  samples_per_keyframe: 6000
  new_submap_samples: 15000
