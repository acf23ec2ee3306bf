# colour camera of an unregistered RGB-D sensor (lsw.io.color_camera; T: depth -> colour, metres)
fx: 523.6589395304982
fy: 523.6589395304982
cx: 317.76081921253353
cy: 240.42062599150216
width: 640
height: 480
T_color_depth:
- [1.0, 0.0, 0.0, -0.0282882432605913]
- [0.0, 1.0, 0.0, -0.0005168499827279959]
- [0.0, 0.0, 1.0, 0.0]
- [0.0, 0.0, 0.0, 1.0]
source: lsw calibrate SENSOR_BENCH (20 frames, edge score 0.4548
  -> 0.6896)
