"""Running experiments: configs, rollouts, training loop, run directories, CLI helpers."""
