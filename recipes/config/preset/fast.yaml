# @package _global_
# preset=fast (issue 21, item 6): HER settings chosen for sample efficiency on the Fetch object
# tasks, from spitis/mrl's DDPG+HER configs (mrl/configs/continuous_off_policy.py: protoge_config,
# best_slide_config; mrl/replays/online_her_buffer.py), with the batch and width kept at what a
# 2-core CPU can afford (docs/method.md "preset=fast" gives each choice and its source).
# Status: a candidate; its Push runs (3 seeds to 300k, 100 test episodes) are not yet measured.
# Left at baselines' values where mrl's benchmark differs (see preset=mrl, which takes them):
# no initial random actions (mrl 10k steps), stored desired goals from the first batch (mrl after
# 25k), action penalty 1.0 (mrl 0.01), one target step per cycle of 50 updates (mrl every 10).
# A cycle is 2 episodes (100 env steps) and an epoch 50 cycles (5,000 steps): 60 epochs = 300k.
model:
  layer_norm: true          # mrl: LayerNorm after each hidden layer
replay:
  kind: her
  actual_fraction: 0.5      # mrl futureactual_2_2: 0.4 future, 0.4 stored desired goals, 0.2 original
trainer:
  epochs: 60
  episodes_per_cycle: 2
  updates_per_cycle: 50     # mrl optimize_every 2: one update per 2 env steps (baselines: 40 per 100)
  batch_size: 1024          # mrl 2000; half of it, for the CPU (an update costs ~linear in the batch)
  test_episodes: 100
  eval_envs: 10
  eval_seed: 1000000        # the same 100 test episodes at every evaluation
explore:
  noise_eps: 0.1            # mrl action_noise 0.1
  random_eps: 0.1           # mrl eexplore 0.1 in protoge_config (its HER benchmark's best_slide_config: 0.2)
