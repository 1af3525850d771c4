%YAML 1.2
---
# avapp camera model of eye 'front_right' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: front_right
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 562.74000000000001, 0., 637.07000000000005, 0.,
       563.26999999999998, 360.08999999999997, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.18804000000000001, 0.030779999999999998,
       0.00039100000000000002, 0.000446, -0.0019170000000000001 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 0.0022571790510571379, -0.17227747293927298,
       0.98504587581512681, 0.20000000000000001, -0.99999532440936179,
       0.0016433782641597152, 0.0025788499949227911,
       -0.029999999999999999, -0.0020630807417299042,
       -0.98504709107003585, -0.17227295804134246, 0.14999999999999999,
       0., 0., 0., 1. ]
