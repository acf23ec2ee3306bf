# lsw's synthetic loop scene (lsw.io.synthetic, exact ground truth, clean RGB-D): Replica-like
# weights (rendered data), keyframe every 5 frames, TUM-sized sample counts.
inherit_from: replica.yaml
tracking:
  iterations: 60
mapping:
  keyframe_every: 5
  samples_per_keyframe: 30000
  new_submap_samples: 100000
