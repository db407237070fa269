%YAML:1.0
---
# A 150-degree (horizontal, 112 high) fisheye on the 640x480 downward camera: the equidistant
# model in OpenCV's FileStorage YAML (cv::fisheye::calibrate's K and D, with the model named).
# It covers the 640x480 pinhole of 120 degrees the shipped policies were trained on: the
# companion and `evaluate` rectify its frames to that pinhole before the LVS.
image_width: 640
image_height: 480
distortion_model: equidistant
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 2.39765e+02, 0., 3.195e+02, 0., 2.39765e+02, 2.395e+02, 0., 0.,
       1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 4
   dt: d
   data: [ 2.0e-02, -5.0e-03, 0., 0. ]
