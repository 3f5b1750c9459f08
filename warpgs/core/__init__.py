"""Containers and ops: Gaussians, Cameras, the Warp ops (knn, voxel pooling, point convolution, rigid fits),
the rasteriser, image and point-cloud metrics, and the ops on Warp arrays (arrays)."""
