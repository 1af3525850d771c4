%YAML 1.2
---
# avapp camera model of eye 'left_left' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: left_left
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 558.87, 0., 641.72000000000003, 0., 559.13999999999999,
       356.69, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.19250999999999999, 0.031199999999999999, 0.000183,
       0.00032000000000000003, -0.001895 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 1., 0., 0., 0.75, 0., -0.17364817799204424,
       0.98480775295488177, 0.94999999999999996, 0.,
       -0.98480775295488177, -0.1736481779920441, 1.05, 0., 0., 0., 1. ]
