"""The learned few-view prior: EfficientNet features lifted into the voxel grid, refined by a small
3D network into the density and feature grids of :class:`~voxfuse.fields.voxel_field.VoxelField`,
trained over many objects with a 2D re-rendering loss (plus depth and mask terms)."""
