%YAML 1.2
---
# avapp stereo rig 'r2g': one entry per stereo camera, eye files beside this one
# stereo: the pair's calibration (OpenCV's stereo sample names, avapp.pipeline.stereo_rectify)
rig_name: r2g
pairs:
   -
      name: front
      left: "front_left.yaml"
      right: "front_right.yaml"
      stereo: "front_stereo.yaml"
   -
      name: rear
      left: "rear_left.yaml"
      right: "rear_right.yaml"
      stereo: "rear_stereo.yaml"
   -
      name: left
      left: "left_left.yaml"
      right: "left_right.yaml"
      stereo: "left_stereo.yaml"
   -
      name: right
      left: "right_left.yaml"
      right: "right_right.yaml"
      stereo: "right_stereo.yaml"
