"""CPU rasterizer: meshes to color, depth and mask for a pinhole camera (simulator, tracker view models,
render-and-compare)."""
