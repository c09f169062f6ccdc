# CVIR-Lab MarsData Mastcam rock masks: yellow = rock, black = everything else; all pixels labelled.
name: marsdata
encoding: rgb
ignore: null
classes:
  - {name: ground, rgb: [0, 0, 0], color: "#c98f5a", navigable: true}
  - {name: rock, rgb: [255, 255, 0], color: "#2b2b2b", navigable: false}
