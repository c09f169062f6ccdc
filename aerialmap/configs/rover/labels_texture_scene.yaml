# The embedded texture scene (aerialmap.rover.scenes.texture_scene): skimage.data photographs as terrain.
name: texture_scene
encoding: grey
ignore: 255
classes:
  - {name: regolith, value: 0, color: "#c9a27a", navigable: true}
  - {name: gravel, value: 1, color: "#8a7f74", navigable: true}
  - {name: brick, value: 2, color: "#a4412f", navigable: false}
  - {name: grass, value: 3, color: "#6aa84f", navigable: true}
