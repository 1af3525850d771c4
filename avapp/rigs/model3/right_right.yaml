%YAML 1.2
---
# avapp camera model of eye 'right_right' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: right_right
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 560.38, 0., 636.55999999999995, 0., 560.85000000000002,
       363.00999999999999, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.18748000000000001, 0.031579999999999997,
       0.00012400000000000001, 0.000107, -0.001936 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ -0.99999532440936201, 0.0016433782641601012,
       0.0025788499949229949, 0.75, -0.0022571790510572459,
       0.17227747293927284, -0.98504587581512626, -0.94999999999999996,
       -0.0020630807417296609, -0.98504709107003574,
       -0.17227295804134252, 1.05, 0., 0., 0., 1. ]
