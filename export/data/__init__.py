"""Training data: the synthetic indoor generator (synth/) and loaders of public layouts."""
