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
   data: [ 558.26999999999998, 0., 644.35000000000002, 0., 557.87,
       357.37, 0., 0., 1. ]
distortion_coefficients: !!opencv-matrix
   rows: 1
   cols: 5
   dt: d
   data: [ -0.18975, 0.03074, 0.00045399999999999998,
       9.8999999999999994e-05, -0.0019 ]
# pose of the optical frame (z forward, x right, y down) in base_link, m
T_base_camera: !!opencv-matrix
   rows: 4
   cols: 4
   dt: d
   data: [ 1., 0., 0., -0.029999999999999999, 0., -0.17364817799204424,
       0.98480775295488177, 0.085000000000000006, 0.,
       -0.98480775295488177, -0.1736481779920441, 0.14999999999999999,
       0., 0., 0., 1. ]
