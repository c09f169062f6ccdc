# AI4Mars (MSL NavCam) terrain labels: grey value per pixel, 255 = unlabelled.
name: ai4mars
encoding: grey
ignore: 255
classes:
  - {name: soil, value: 0, color: "#c98f5a", navigable: true}
  - {name: bedrock, value: 1, color: "#6f5d55", navigable: true}
  - {name: sand, value: 2, color: "#f2d28b", navigable: false}
  - {name: big_rock, value: 3, color: "#2b2b2b", navigable: false}
