"""Containers and ops: Gaussians, Cameras, the Warp ops (knn, point convolution, rigid fits), the
rasteriser, image and point-cloud metrics, and the Warp-array entry points (arrays)."""
