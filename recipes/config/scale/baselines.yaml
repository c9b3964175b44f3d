# @package _global_
# baselines HER with one MPI worker (the schema's defaults, torchrl_hcg/trainers/config.py): an epoch is 50 cycles of
# 2 episodes and 40 updates of batch 256 (5,000 env steps); 10 test episodes.
