"""Per-scene fitting: configuration, losses, the sparse optimiser, checkpoints and the loop."""
