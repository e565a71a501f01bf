# TorchRL Collector: the batched env stepped in this process.
kind: sync
frames_per_batch: 1000     # env frames (worlds × steps) collected between training rounds
total_frames: 800_000      # frames of the whole run
init_random_frames: 10_000 # uniformly random actions first, to fill the buffer
