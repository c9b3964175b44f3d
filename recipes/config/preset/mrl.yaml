# @package _global_
# preset=mrl (issue 21, item 6): the HER settings of spitis/mrl's Fetch benchmark
# (experiments/benchmarks/train_her.py, which uses mrl/configs/continuous_off_policy.py:
# best_slide_config) at 3x256 and batch 1,024 where mrl has 3x512 and 2,000, for a 2-core CPU:
# futureactual relabelling after a 25k warm-up, LayerNorm, one update per 2 env steps, 10k steps
# of uniformly random actions first, random actions 0.2 of the time, action penalty 0.01, a
# target step every 10 updates (docs/method.md "preset=mrl"). preset=fast is this at batch 2,000.
# Status: HER on FetchPush-v4 at 300k: 0.91, 0.35, 0.88 (seeds 0-2; docs/runs/preset_mrl, bf16; results.md §8).
# A cycle is 2 episodes (100 env steps) and an epoch 50 cycles (5,000 steps): 60 epochs = 300k.
model:
  layer_norm: true            # mrl: LayerNorm after each hidden layer
replay:
  kind: her
  actual_fraction: 0.5        # mrl futureactual_2_2: 0.4 future, 0.4 stored desired goals, 0.2 original
  actual_warm_up: 25000       # mrl future_warm_up: no stored desired goals before 25k stored transitions
trainer:
  epochs: 60
  episodes_per_cycle: 2
  updates_per_cycle: 50       # mrl optimize_every 2: one update per 2 env steps
  batch_size: 1024            # mrl 2000
  test_episodes: 100
  eval_envs: 10
  eval_seed: 1000000          # the same 100 test episodes at every evaluation
explore:
  noise_eps: 0.1              # mrl action_noise 0.1
  random_eps: 0.2             # mrl eexplore 0.2 (best_slide_config)
  initial_random_steps: 10000 # mrl initial_explore 10000
optim:
  action_l2: 0.01             # mrl action_l2_regularization 1e-2 (best_slide_config)
  target_update_every: 10     # mrl target_network_update_freq 10 with frac 0.05 = polyak 0.95
