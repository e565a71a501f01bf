# TorchRL TensorboardLogger: curves under <run_dir>/tensorboard.
backend: tensorboard
