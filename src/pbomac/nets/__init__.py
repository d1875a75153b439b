"""Networks whose weights are mean-field Gaussian distributions."""
