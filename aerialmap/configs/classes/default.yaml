# The papers' four aerial classes. ASPRS codes let the same list be read from classified LAS files.
name: default
classes:
  - {name: road, color: "#8c8c8c", asprs: [11]}
  - {name: grass, color: "#9be36b", asprs: [3]}
  - {name: tree, color: "#1f7a2e", asprs: [4, 5]}
  - {name: building, color: "#d4472f", asprs: [6]}
