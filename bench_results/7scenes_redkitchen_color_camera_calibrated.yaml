# colour camera of an unregistered RGB-D sensor (lsw.io.color_camera; T: depth -> colour, metres)
fx: 525.4259420484284
fy: 525.4259420484284
cx: 322.03965267853044
cy: 236.5095814098399
width: 640
height: 480
T_color_depth:
- [1.0, 0.0, 0.0, -0.02989280952113899]
- [0.0, 1.0, 0.0, 0.0060834900036197135]
- [0.0, 0.0, 1.0, 0.0]
- [0.0, 0.0, 0.0, 1.0]
source: lsw calibrate ../shared/data/7scenes-redkitchen-0-499 (20 frames, edge
  score 0.4547 -> 0.6594)
