# @package _global_
# The paper's scale (Sec. 4: "20 workers each with 2 rollouts which average the parameters
# after every update"), in one process (docs/method.md "Scale"):
# every cycle 20 x 2 = 40 episodes, then 40 updates whose gradient is the mean over the 20
# workers' batches of 256 = one batch of 5,120 at the same learning rate; 50 cycles an epoch
# = 100,000 env steps; baselines tests 10 episodes per worker = 200. env.num_workers is only
# how many collector processes share the 40 episodes (it must divide 40): 2 on a 2-core
# machine, 4, 5, 8, 10, 20 or 40 on a bigger one, the same run either way.
env:
  num_workers: 2
threads: 2              # the learner has the cores while the collectors wait (synchronous loop)
replay:
  size: 2000000         # 20 workers' buffers of 1e6 never evict in 2M steps: neither does this one
trainer:
  epochs: 10            # 1M env steps
  cycles_per_epoch: 50
  episodes_per_cycle: 40
  updates_per_cycle: 40
  batch_size: 5120
  test_episodes: 200
  eval_envs: 20
  eval_seed: 1000000    # the same 200 test episodes at every evaluation, for every method and seed
