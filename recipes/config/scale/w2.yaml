# @package _global_
# baselines HER with 2 MPI workers (docs/method.md "Scale"): every cycle 2 x 2 episodes, and 40
# updates whose gradient is the mean over the workers' batches of 256 = one batch of 512.
# An epoch is 10,000 env steps. The committed results_w2 runs used these settings.
env:
  num_workers: 2
trainer:
  episodes_per_cycle: 4
  batch_size: 512
