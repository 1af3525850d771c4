%YAML 1.2
---
# avapp camera model of eye 'front_left' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: front_left
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 558.59000000000003, 0., 640.62, 0., 558.13999999999999,
       355.11000000000001, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.19122, 0.031320000000000001, -0.00038900000000000002,
       -0.000457, -0.0018929999999999999 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 0., -0.17364817799204424, 0.98480775295488177,
       0.20000000000000001, -1., 0., 0., 0.029999999999999999, 0.,
       -0.98480775295488177, -0.1736481779920441, 0.14999999999999999,
       0., 0., 0., 1. ]
