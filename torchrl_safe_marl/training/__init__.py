"""The parts of the Hydra training app: builders, update step, metrics, checkpoints."""
