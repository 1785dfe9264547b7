"""Image and depth metrics, and the evaluation of a run on its test split."""
