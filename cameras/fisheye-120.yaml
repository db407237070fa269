# A 120-degree (horizontal) fisheye on the 640x480 downward camera: the equidistant model
# (OpenCV's fisheye, ROS's "equidistant"), in the camera_info YAML that ROS's
# camera_calibration writes. Its frames are 90 degrees high, too few for the 640x480 pinhole of
# 120 degrees the shipped policies were trained on (105 degrees high): the companion refuses it
# for them, with one line. fisheye-150.yaml covers that pinhole.
image_width: 640
image_height: 480
camera_name: downward_fisheye_120
camera_matrix:
  rows: 3
  cols: 3
  data: [300.789, 0, 319.5, 0, 300.789, 239.5, 0, 0, 1]
distortion_model: equidistant
distortion_coefficients:
  rows: 1
  cols: 4
  data: [0.02, -0.005, 0, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [300.789, 0, 319.5, 0, 0, 300.789, 239.5, 0, 0, 0, 1, 0]
