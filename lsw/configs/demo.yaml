# `lsw demo`: the "small" synthetic loop scene (160×120, 60 frames) on a 2-core CPU in < 5 minutes:
# images downscaled 2× (80×60), fewer iterations than the paper, learning rates decayed 10× over
# each tracking run (lsw option) so that 60 iterations settle; loop closure on.
inherit_from: synthetic.yaml
tracking:
  iterations: 60
mapping:
  keyframe_every: 5
  iterations: 40
  new_submap_iterations: 80
  samples_per_keyframe: -1
  new_submap_samples: -1
submaps:                 # the small loop stays within ~0.5 m / 45° of its start: smaller
  translation_threshold: 0.25   # thresholds so the demo shows several submaps
  rotation_threshold_deg: 20.0
run:
  downscale: 2
loop:
  enabled: true            # detection / 3DGS registration / PGO over the 5 submaps (+~6 s)
