%YAML 1.2
---
# avapp stereo rig 'model3': one entry per stereo camera, eye files beside this one
rig_name: model3
pairs:
   -
      name: front
      left: "front_left.yaml"
      right: "front_right.yaml"
   -
      name: rear
      left: "rear_left.yaml"
      right: "rear_right.yaml"
   -
      name: left
      left: "left_left.yaml"
      right: "left_right.yaml"
   -
      name: right
      left: "right_left.yaml"
      right: "right_right.yaml"
