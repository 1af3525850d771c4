%YAML 1.2
---
# avapp camera model of eye 'left_right' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: left_right
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 561.11000000000001, 0., 634.52999999999997, 0.,
       561.02999999999997, 361.45999999999998, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.19108, 0.030509999999999999, -0.00022599999999999999,
       8.1000000000000004e-05, -0.001916 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 0.99999532440936201, -0.0016433782641601012,
       -0.0025788499949229949, 0.029999999999999999,
       0.0022571790510572459, -0.17227747293927284, 0.98504587581512626,
       0.085000000000000006, -0.0020630807417296609,
       -0.98504709107003574, -0.17227295804134252, 0.14999999999999999,
       0., 0., 0., 1. ]
