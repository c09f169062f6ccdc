"""Per-cell feature extraction: ground, colour, reflectance, geometry, windows."""
