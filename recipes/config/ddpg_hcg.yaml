# Default recipe config. Every default equals the baselines HER value (one worker) unless
# marked otherwise; see docs/method.md and ../shared facts for the sources.
defaults:
  - _self_
  - scale: baselines    # baselines (1 worker) | w2 (2 workers' settings) | paper (20 workers x 2 rollouts); recipes/config/scale/

seed: 0
device: cpu
threads: 1            # torch intra-op threads of the learner process
resume: null          # path of a run folder (or its checkpoint/) to continue; auto: logger.run_dir if it has one
overwrite: false      # true: a fresh run may replace the run already in logger.run_dir (else refused)

env:
  name: FetchReach-v4
  num_workers: 1      # env worker processes; > 1 uses MultiSyncCollector
  envs_per_worker: 1  # envs stepped together in each worker, one policy call per step for all (a batched
                      # GoalGymEnv); episodes_per_cycle % (num_workers * envs_per_worker) == 0; > 1 seeds
                      # the envs differently (other episodes than 1); see benchmarks/README.md (a)
  kwargs: {}          # passed to make_goal_env (gym.make kwargs, or PointMassGoalEnv options)

replay:
  kind: hcg           # hcg | her | ebp | cher (everything else equal)
  strategy: future    # future | final | episode | random
  replay_k: 4         # relabel probability 1 - 1/(1+k) = 0.8
  size: 1000000       # transitions (rounded down to whole episodes)
  storage: tensor     # tensor (RAM) | memmap (files in the run folder)

model:
  hidden: [256, 256, 256]
  goal_input: absolute  # absolute | relative | both
  norm_eps: 0.01
  norm_clip: 5.0
  clip_obs: 200.0

optim:
  actor_lr: 0.001
  critic_lr: 0.001
  polyak: 0.95
  gamma: null         # null: 1 - 1/T (0.98 for Fetch, 0.99 for Hand)
  action_l2: 1.0
  clip_return: true   # clip targets to [-1/(1-gamma), 0]
  # speed of the update (benchmarks/README.md); the defaults are the exact fp32 recipe
  precision: fp32     # fp32 | bf16 (autocast matmuls, fp32 weights/targets/losses) | auto: bf16 on AMX/AVX-512-BF16 CPUs
  fused: auto         # fused Adam: true | false | auto (= on when precision is bf16 or compile is true)
  compile: false      # torch.compile the networks' calls and the Adam steps (measured slower on CPU)
  sample_block: false # draw a cycle's updates_per_cycle batches in one sample call (other draw order)

explore:
  noise_eps: 0.2
  random_eps: 0.3

# HCG (replay.kind=hcg); every choice is explained in docs/method.md
hcg:
  curriculum: true        # ablation switch: false = HER future goals (no GMM curriculum)
  lower_bound: true       # ablation switch: false = the usual DDPG target (F still logged)
  relative_goals: true    # ablation switch: false = index/curriculum on g instead of g~ = g - g_s
  num_clusters: 64        # K, k-means clusters (Sec. 3.2)
  state_weight: 1.0       # l of Eq. 3 (on normalised features); balanced: sqrt(goal_dim/obs_dim), both terms alike
  num_neighbours: 8       # n
  radius: 1.0             # eps1, neighbourhood radius of Eq. 3 (normalised units)
  lipschitz: 5.0          # L of Eqs. 5-6
  eps2: 1.0               # likelihood threshold of Eq. 6 (F <= eps2: use the bound)
  bound_mode: replace     # replace: Eq. 6 as written | max: the bound may only raise the value
  familiarity: threshold  # unfamiliar if: threshold: F <= eps2 (Eq. 6 as written) | lipschitz: |Q - Q_i| > L d_i for a neighbour (Eq. 5 broken)
  min_neighbours: 1       # the bound applies (and p_ve counts a point) only with at least this many neighbours
  alpha: -0.5             # skew exponent of p_he, in [-1, 0]
  rebuild_every: 50       # episodes between index / k-means rebuilds
  curriculum_every: 10    # cycles between curriculum (GMM) updates
  validity_points: 4096   # indexed experiences whose F is evaluated per curriculum update
  max_index_points: 100000 # indexed points per rebuild; null (or all): the whole buffer, IVF above flat_max_size
  hindsight_fraction: 0.5 # share of indexed points under build-time hindsight goals
  p_ve_points: all        # all: p_ve counts every valid indexed point (paper) | hindsight: hindsight-goal points only
  num_candidates: 8       # SIR candidates per relabelled transition
  candidate_pool: future  # future: SIR over the episode's future goals, relabelled rows only | pool: every row, original + future + stored goals (the pool p_ve counts)
  pool_candidates: 8      # candidate_pool=pool: goals of uniformly drawn stored transitions per row
  neighbour_dtype: auto   # auto: bfloat16 on a CPU with native bf16 (AMX, AVX-512-BF16), else float32
  candidate_factor: 4     # FAISS candidates per neighbour, reranked by Eq. 3
  flat_max_size: 4096     # flat FAISS index up to this many points, IVF above
  ivf_nprobe: 2

# HER with Energy-Based Prioritization (replay.kind=ebp; Fetch object and Hand tasks)
ebp:
  clip_energy: 0.5
  temperature: 1.0        # episodes drawn with p ~ E^(1/(temperature + 0.01))
  energy: trajectory      # trajectory: EBP's energy | constant: one energy for all episodes (= HER, a check)

# Curriculum-guided HER (replay.kind=cher); defaults follow the CHER code (128 -> 64)
cher:
  num_candidates: 128
  num_selected: 64
  num_neighbours: 5       # k of the goals' nearest-neighbour graph
  lambda_growth: 1.0e-4   # lambda = (1 + growth)^learning_step
  lambda_reset: never     # never: learning_step counts all run (lambda reaches ~400 at 60k updates) | epoch: restarts every epoch (the CHER code)
  stochastic: true        # lazier-than-lazy greedy
  subset_size: null       # items per stochastic greedy step; null: ceil(N/k ln(1/0.1)) = 5 (CHER code: 3)
  symmetric: true         # symmetrised kNN graph (CHER code: false, directed)
  self_similarity: true   # each goal covers itself (CHER code: false)
  grouped: true           # B/64 independent 128 -> 64 selections (CHER's size); false: one 2B -> B selection

trainer:
  epochs: 50
  cycles_per_epoch: 50
  episodes_per_cycle: 2
  updates_per_cycle: 40
  batch_size: 256
  test_episodes: 10
  eval_envs: 1          # evaluation envs stepped together (one policy call per step); test_episodes % eval_envs == 0
  eval_seed: null       # null: eval env seeded seed+10000, its episodes run on | int: the same episodes at every evaluation, for every method and seed
  checkpoint_every: 1   # epochs; 0 disables checkpoints

logger:
  backends: [csv, wandb]
  wandb_mode: offline   # offline (no account; `wandb sync` later) | online | disabled
  project: torchrl-hcg
  run_dir: runs/${env.name}/${replay.kind}/seed${seed}_${now:%Y%m%d-%H%M%S}
  progress: true

hydra:
  output_subdir: null   # no .hydra/ in the run folder: a refused command must not touch an existing run
  run:
    dir: ${logger.run_dir}
  sweep:
    dir: multirun/${now:%Y%m%d-%H%M%S}
    subdir: ${env.name}_${replay.kind}_seed${seed}
  job:
    chdir: false
