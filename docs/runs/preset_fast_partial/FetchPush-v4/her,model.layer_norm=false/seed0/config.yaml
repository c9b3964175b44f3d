seed: 0
device: cpu
threads: 1
resume: null
overwrite: false
env:
  name: FetchPush-v4
  num_workers: 1
  envs_per_worker: 1
  kwargs: {}
  collection: sync
  backend: local
  ray_address: null
replay:
  kind: her
  strategy: future
  replay_k: 4.0
  actual_fraction: 0.5
  actual_warm_up: 25000
  size: 1000000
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
  layer_norm: false
optim:
  actor_lr: 0.001
  critic_lr: 0.001
  polyak: 0.95
  gamma: null
  action_l2: 0.01
  clip_return: true
  precision: bf16
  fused: auto
  compile: false
  sample_block: false
  target_update_every: 10
explore:
  noise_eps: 0.1
  random_eps: 0.2
  initial_random_steps: 10000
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
  bound_values: unfamiliar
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
  weighting: ratio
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
  include_first: true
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
  epochs: 30
  cycles_per_epoch: 50
  episodes_per_cycle: 2
  updates_per_cycle: 50
  batch_size: 2000
  test_episodes: 100
  eval_envs: 10
  eval_seed: 1000000
  checkpoint_every: 1
logger:
  backends:
  - csv
  - wandb
  wandb_mode: offline
  project: torchrl-hcg
  run_dir: her,model.layer_norm=false/seed0
  progress: false
