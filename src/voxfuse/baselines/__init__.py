"""Classical reconstruction baselines run by the same tool on the same frames (TSDF fusion)."""
