%YAML 1.2
---
# avapp camera model of eye 'rear_right' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: rear_right
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 561.52999999999997, 0., 641.57000000000005, 0., 561.,
       358.24000000000001, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.18689, 0.031199999999999999, 0.00043100000000000001,
       -0.00029300000000000002, -0.00191 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ -0.0022571790510571379, 0.17227747293927298,
       -0.98504587581512681, -2.25, 0.99999532440936179,
       -0.0016433782641597152, -0.0025788499949227911,
       0.14999999999999999, -0.0020630807417299042, -0.98504709107003585,
       -0.17227295804134246, 1., 0., 0., 0., 1. ]
