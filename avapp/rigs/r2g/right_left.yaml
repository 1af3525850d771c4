%YAML 1.2
---
# avapp camera model of eye 'right_left' (avapp.camera)
# pixels: (0, 0) is the centre of the top-left pixel; distortion [k1 k2 p1 p2 k3]
camera_name: right_left
image_width: 1280
image_height: 720
camera_matrix: !!opencv-matrix
   rows: 3
   cols: 3
   dt: d
   data: [ 560.57000000000005, 0., 641.28999999999996, 0., 560.13,
       361.67000000000002, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.19114, 0.030929999999999999, -0.000455,
       1.2999999999999999e-05, -0.0018979999999999999 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ -1., 0., 0., 0.029999999999999999, 0., 0.17364817799204424,
       -0.98480775295488177, -0.085000000000000006, 0.,
       -0.98480775295488177, -0.1736481779920441, 0.14999999999999999,
       0., 0., 0., 1. ]
