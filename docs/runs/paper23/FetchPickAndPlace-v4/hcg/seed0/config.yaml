seed: 0
device: cpu
threads: 2
resume: runs/FetchPickAndPlace-v4/hcg/seed0
overwrite: false
env:
  name: FetchPickAndPlace-v4
  num_workers: 2
  envs_per_worker: 1
  kwargs: {}
  collection: sync
  backend: local
  ray_address: null
replay:
  kind: hcg
  strategy: future
  replay_k: 4.0
  size: 2000000
  storage: tensor
model:
  hidden:
  - 256
  - 256
  - 256
  goal_input: absolute
  norm_eps: 0.01
  norm_clip: 5.0
  clip_obs: 200.0
optim:
  actor_lr: 0.001
  critic_lr: 0.001
  polyak: 0.95
  gamma: null
  action_l2: 1.0
  clip_return: true
  precision: fp32
  fused: auto
  compile: false
  sample_block: false
explore:
  noise_eps: 0.2
  random_eps: 0.3
hcg:
  curriculum: true
  lower_bound: true
  relative_goals: true
  num_clusters: 64
  state_weight: 1.0
  num_neighbours: 8
  radius: 1.0
  lipschitz: 5.0
  eps2: null
  bound_mode: replace
  familiarity: threshold
  min_neighbours: 1
  alpha: -0.5
  rebuild_every: 50
  curriculum_every: 10
  validity_points: 4096
  max_index_points: 100000
  hindsight_fraction: 0.5
  p_ve_points: all
  num_candidates: 8
  candidate_pool: future
  pool_candidates: 8
  density_impl: quadratic
  density_chunk: 16384
  neighbour_dtype: auto
  candidate_factor: 4
  flat_max_size: 4096
  ivf_nlist: null
  ivf_nprobe: 2
ebp:
  clip_energy: 0.5
  temperature: 1.0
  energy: trajectory
cher:
  num_candidates: 128
  num_selected: 64
  num_neighbours: 5
  lambda_growth: 0.0001
  lambda_reset: never
  stochastic: true
  subset_size: null
  symmetric: true
  self_similarity: true
  grouped: true
trainer:
  epochs: 10
  cycles_per_epoch: 50
  episodes_per_cycle: 40
  updates_per_cycle: 40
  batch_size: 5120
  test_episodes: 200
  eval_envs: 20
  eval_seed: 1000000
  checkpoint_every: 1
logger:
  backends:
  - csv
  - wandb
  wandb_mode: offline
  project: torchrl-hcg
  run_dir: runs/FetchPickAndPlace-v4/hcg/seed0
  progress: false
