# `lsw demo`: the "small" synthetic loop scene on a 2-core CPU in < 5 minutes.
inherit_from: synthetic.yaml
tracking:
  iterations: 30
mapping:
  keyframe_every: 5
  iterations: 30
  new_submap_iterations: 60
  samples_per_keyframe: 4000
  new_submap_samples: 12000
loop:
  enabled: false
