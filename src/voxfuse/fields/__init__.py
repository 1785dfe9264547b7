"""Neural volumetric fields: voxel feature grids decoded by a small MLP."""

from .voxel_field import GridConfig, VoxelField

__all__ = ["GridConfig", "VoxelField"]
