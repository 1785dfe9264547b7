"""Outputs of a fitted scene: rendered images and depth (later meshes, point clouds, voxels)."""
