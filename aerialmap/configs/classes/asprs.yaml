# Truth from the ASPRS classes stored in LAS files (LiDAR HD and most national surveys).
# Codes not listed are ignored (neither trained on nor scored).
name: asprs
classes:
  - {name: ground, color: "#b5a27a", asprs: [2, 11]}
  - {name: low_vegetation, color: "#9be36b", asprs: [3]}
  - {name: tree, color: "#1f7a2e", asprs: [4, 5]}
  - {name: building, color: "#d4472f", asprs: [6]}
  - {name: water, color: "#3a7bd5", asprs: [9]}
