# @package _global_
# preset=fast (issue 21, item 6): HER for FetchPush-v4 within 300k env steps. It is preset=mrl
# (spitis/mrl's Fetch HER benchmark settings: experiments/benchmarks/train_her.py with
# mrl/configs/continuous_off_policy.py best_slide_config) at mrl's own batch, 2,000 instead of
# 1,024, with 3x256 networks (mrl 3x512) and bf16 matmuls where the CPU has them natively
# (optim.precision=auto; fp32 weights, targets and losses). docs/method.md "preset=fast".
# Status (24 Dec 2026): HER on FetchPush-v4 at 300k 0.92, 0.93, 0.94, 0.9 first at 165k, 120k,
# 240k (seeds 0-2, 100 fixed test episodes; docs/runs/preset_fast, results.md §8).
# Until 24 Dec this name held a candidate without mrl's random start, warm-up, action penalty
# and target rate (tag fast-21); its one run stayed at the zero-action level through 180k.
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
  batch_size: 2000            # mrl batch_size 2000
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
  precision: auto             # bf16 matmuls where native (AMX or AVX-512-BF16), fp32 elsewhere
