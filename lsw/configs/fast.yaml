# The fast front end (lsw options, not paper values): an overlay the per-dataset presets inherit after
# their paper preset (`inherit_from: [tum-paper.yaml, fast.yaml]`); `tum-paper`, `replica-paper`, ...
# run the paper's exact settings. Gauss-Newton tracking (lsw.slam.frontend.tracking_gn) on the normal
# equations registration uses, coarse to fine, against the frustum-culled submap, with failure recovery.
tracking:
  method: gn
  cull: true
  recovery: true
  fail_loss_ratio: 3.0     # a frame whose final loss is > 3x the median of the last 10 failed
  depth_only_retry: true   # ... and still failed after the odometry retry: aligned once more on depth alone
                           # (measured, H200, tum: sensor-like benchmark 500 frames ATE 1.07 -> 0.68 cm, its three
                           # auto-exposure steps no longer start submaps; 500 real 7-Scenes frames unchanged)
mapping:
  overlap: true            # keyframe updates overlap the next frames' tracking (measured, H200: bench scene
                           # 23.0 -> 23.2 FPS, 500 real frames 17.1 -> 18.8 FPS, ATE unchanged)
  # lean mapping: a keyframe when the camera moved 10 cm / 10 deg since the last one (at most 10 frames
  # apart), 40 iterations with an early stop on a loss plateau (measured on the small synthetic loop,
  # 60 frames, CPU: ATE 0.73 cm as with the paper's every-5-frames / 100 iterations, 2.6x less time)
  keyframe_selection: motion
  keyframe_translation: 0.1
  keyframe_rotation_deg: 10.0
  keyframe_every: 10
  iterations: 40
  early_stop_window: 10
  early_stop_rel: 0.005
