# DeformNet recipe: collect -> train representation -> train dynamics -> iCEM MPC rounds -> evaluate.
# Every key the recipe reads is declared here; task/ and preset/ files only change values, and an unknown
# key (on the command line, with or without '+', or in a task/preset file) is an error.
defaults:
  - _self_          # first: preset/ and task/ override the values below
  - preset: cpu
  - task: pinch     # last: a task may size itself (synthetic_poke does)

run_name: ${task.name}-${preset.name}-seed${seed}
seed: 0
device: cpu              # torch device for the models; the simulator's is env.sim_device
output_dir: results/${run_name}
resume: false            # continue from output_dir/checkpoint.pt (after a crash or kill)
checkpoint_every: 60     # seconds of collection or training between checkpoints (0: after every trajectory / block)
train_block: 50          # updates per block; checkpoints are considered between blocks
# interleaved: a block of representation and one of dynamics in turn, the buffer re-encoded after each
# representation block (Sec. IV-D: the dynamics gets the representation's latest weights every 50 epochs;
# measured better on the Pinch quickstart, README) | sequential: the representation first, then the
# dynamics on embeddings re-encoded once (Sec. III-C's "then we freeze"; SyntheticPoke, for time)
train_order: interleaved
planner: icem            # icem | cem | mppi | random | sim_oracle (iCEM on the true simulator, synthetic_poke)

task:
  name: ???              # set by task/<name>.yaml
  env_id: ???            # gymnasium id, e.g. DeformNet/Pinch-v0
  metrics: ???           # metrics reported in the results table
  table_scale: {}        # metric -> factor for the table (CD and EMD x100 as in the paper's Table I)

preset:
  name: ???

env:
  backend: genesis       # genesis | maniskill2: DeformNet/ManiSkill2-<Task>-v0 (mani-skill2 0.5.3, own venv:
                         # bash scripts/maniskill2_venv.sh; pinch and write only). Its action is ManiSkill2's
                         # Panda controller action (pd_ee_delta_pose), one control step per env step, not
                         # the task's normalised primitive; its levels are generated into
                         # output_dir/maniskill2_levels/<task>
  preset: cpu            # deformnet_envs size preset (views, resolution, particles)
  num_views: null        # null: the preset's
  resolution: null
  max_steps: 5           # primitives per episode
  randomize_lighting: true
  sim_device: cpu
  num_points: 1024       # fused point cloud size (RGBDToPointCloud)
  bounds: [[-0.1, -0.1, 0.001], [0.1, 0.1, 0.12]]  # workspace crop (metres); drops the table

collect:
  random_trajectories: 8     # paper: 100
  rotation_augmentation: false  # also store each trajectory turned by 90/180/270 degrees about z (4x the
                             # data; tasks with that symmetry: pinch, push, pile; deformnet_rl.augmentation)
  random_steps: null         # primitives per random trajectory (null: env.max_steps); fewer, shorter
                             # trajectories put more of the data near the start state
  scripted:                  # exploration around the train goals' scripts (deformnet_rl.exploration), off by default
    trajectories: 0          # after the random ones: this many trajectories, each replaying one train goal's
                             # script (the goals in turn) with Gaussian noise on every action, then random actions;
                             # never a test goal's script. Collected in this process, whatever collect.workers says
    noise: 0.2               # standard deviation of that noise, in normalised action units
  rounds: 1                  # MPC data-collection rounds after the first training
  trajectories_per_round: 2
  buffer_size: 2000          # frames kept on disk (LazyMemmapStorage)
  workers: 1                 # environment processes (TorchRL's multi-process Collector); each builds its own scene
  backend: local             # local: those processes on this machine | ray: TorchRL's RayCollector, on a Ray
                             # cluster or a local Ray instance (README "Scaling out"; pip install '.[ray]')
  ray:                       # collect.backend=ray only
    address: null            # a running cluster ("host:6379", as `ray start --head` prints, or "auto"); null:
                             # start a local Ray instance with one CPU per worker
    num_cpus: 1              # CPUs Ray reserves for each worker (its remote actor)
    memory_gb: 2.0           # memory Ray reserves for each worker

representation:
  deformation_dim: 64
  appearance_dim: 16
  updates: 300               # NeRFLoss gradient steps per training round
  epochs: null               # instead of `updates`: passes over the stored transitions per round (the paper's unit),
                             # updates = ceil(epochs x stored / batch_size), so they grow with the data (null: `updates`)
  rounds: null               # train the representation in the first N training rounds only (null: every round);
                             # later rounds train the dynamics on the frozen encoder (Sec. III-C's "then we freeze").
                             # best: every round until the held-out encoder rho (diagnostics) falls below an earlier
                             # round's; then that round's encoder and NeRF come back, frozen, and the dynamics re-fit
  best_by: embedding_cd      # what rounds=best compares: embedding_cd (the encoder rho over pairs of held-out states) |
                             # goal_train (how the distance to each train goal's embedding ranks the held-out states
                             # by their true cost to it, the planner's objective; encoder/goal_spearman_within_goal_train)
  freeze_on: any_fall        # when rounds=best freezes: any_fall (this round's figure below the best round's, what was
                             # measured) | fall_beyond_noise (the paired 95% bootstrap interval over held-out states of
                             # this round's rho minus the best round's lies below zero; a fall inside the noise trains
                             # on; needs best_by=embedding_cd). See docs/learning.md, "Choosing the round by the encoder's rho"
  batch_size: 4              # observations per step
  num_rays: 512              # random rays per observation across all views
  lr: 5.0e-4
  nerf_hidden_dim: 256       # width of the density MLP (the paper's feature F stays 256-d)
  nerf_layers: 4             # hidden layers of the density MLP
  num_samples: 32            # coarse samples per ray
  num_fine_samples: 0        # hierarchical samples (0: off)
  near: 0.15
  far: 0.5
  clip_to_workspace: true    # integrate each ray only inside env.bounds (the field is empty outside)
  mask_background: true      # pixels whose depth falls outside env.bounds are supervised as background
  object_ray_fraction: 0.5   # share of rays drawn through object pixels (needs mask_background)
  depth_weight: 0.0          # depth + mask supervision of the renders (needs mask_background; 0: off)
  train_on_next: true        # also train on the ("next", ...) frame of each transition (the last frame)
  cd_alignment:              # an auxiliary loss beside the NeRF's (deformnet_rl.objectives.ChamferAlignmentLoss): the
                             # embedding distances of a batch of stored states made proportional to their particles'
                             # Chamfer distance, the distance the planner's objective stands in for (CD-scored tasks)
    weight: 0.0              # its multiplier (0: off; task/pile.yaml sets 0.001, measured better at three seeds). Its
                             # encoder gradient is ~1000x the NeRF loss's at weight 1 (Push, cpu_long), so 0.001
                             # balances them; docs/learning.md, "The CD alignment in training"
    batch_size: 16           # stored states per update (their 120 pairs); current or next frame at random, as the NeRF's
  log_every: 50

dynamics:
  model: rssm                # rssm: DeformNet's categorical RSSM | ensemble: NeRF-dy's deterministic MLP, K of them
  ensemble:                  # dynamics.model=ensemble (deformnet_rl.latent_dynamics); planning keys apply as for rssm
    members: 5               # 1: NeRF-dy's single MLP
    hidden_dim: 512
    depth: 3
    lr: 1.0e-3
  embedding_latents: deformation  # what the RSSM models: deformation (e_d) | both ([e_d | e_a], the paper)
  belief_dim: 200
  hidden_dim: 200
  num_categoricals: 32
  num_classes: 32
  updates: 300               # RSSM gradient steps per training round
  epochs: null               # instead of `updates`: passes over the stored transitions per round,
                             # updates = ceil(epochs x stored / (batch_size x sequence_length)) (null: `updates`)
  batch_size: 16             # sequences per step
  sequence_length: 4         # SliceSampler slice length
  lr: 6.0e-4
  kl_alpha: 0.8
  free_nats: 1.0
  reward_scale: 100.0         # rewards (negative costs, metres) x this: unit-variance NLL then fits cm
  relabel_fraction: 0.5      # share of sequences whose goal is a stored state (hindsight; CD and SIoU tasks, not D2CD regions)
  relabel_goals: 64          # size of the pool of stored states used as relabeled goals
  future_relabel_fraction: 0.0  # share whose goal is the sequence's own last state (HER "future"; CD and SIoU tasks)
  relabel_regions: false     # D2CD tasks (goal regions): relabel too, a stored state's grains as the target set (D2CD
                             # to its particles; the goal twins are such states); false: no relabeling on those tasks
  action_frequencies: 0      # positional encoding of the action in the recurrent model (0: raw)
  reward_compare: true       # reward head also reads e^ - e_g (predicted embedding against the goal's)
  lambda_prior: 0.0          # weight of one-step prior predictions of embedding and reward (0: eq. 4 only)
  lambda_embedding: 1.0      # weight of eq. (4)'s embedding term (a unit-variance Gaussian's NLL x 2)
  lambda_kl: 1.0             # weight of eq. (4)'s balanced KL term
  decode_initial: false      # also decode e_t from the initial posterior (slice and episode starts), as DreamerV2;
                             # the stop gate then compares the head's decodings at an episode start too
  log_every: 50

planning:
  horizon: 2
  optim_steps: 5             # paper: 50 iterations
  num_candidates: 64
  top_k: 8
  gradient_steps: 2          # iCEM gradient refinement (0: off)
  init_std: 0.5              # iCEM initial std, fraction of the action half-range (ICEMPlanner's init_std)
  bound_handling: clip       # clip | project: how iCEM's samples meet the action bounds (ICEMPlanner)
  noise_beta: 2.0            # iCEM's coloured-noise exponent along the plan (ICEMPlanner's noise_beta)
  noise_edge_power: half     # half | full: the noise spectrum's zero-frequency and Nyquist power (ICEMPlanner)
  return_threshold: null     # stop planning early once the predicted return exceeds it
  particles: 1               # rollouts of each candidate through the stochastic RSSM, averaged (PETS's
                             # particles; ICEMPlanner's num_particles): a candidate whose outcome the model is
                             # unsure of scores lower
  # dynamics.model=ensemble only: each imagined step's reward less this times the members' disagreement on it (the root
  # of their summed variance; MOPO's uncertainty penalty, LatentDynamicsEnv), and the stop gate's gain with it, so the
  # planner keeps to actions the members agree on. 0: off (the members' mean alone)
  disagreement_penalty: 0.0
  seed: null                 # the planner's generator seed (null: the run's seed); vary it to see the closed loop's spread on one model
  # embedding_distance: -|e^ - e_g| summed over the plan (measured best here, README "Does it learn?") |
  # sum: summed reward-head predictions | terminal: the reward head's cost of the final state (eq. 1) |
  # auto: after each round's diagnostics, sum if the reward head ranks the held-out states against the train goals
  # better than the embedding distance does (within a goal), else embedding_distance (needs diagnostics.enabled)
  objective: embedding_distance
  imagine_mode: sample       # sample: prior samples as in training | mode: most likely prior state
  # the stop gate (DeformNetMPCPolicy): an evaluation episode ends before a step whose action the model predicts
  # brings the state no closer to the goal than this (objective's unit). null: off; -inf: gain logged, never stops.
  # 0 (stop when no gain is expected) was chosen on the train goals: lower or equal cost on 7 of 8 models (README).
  # auto: the length of the model's one-step embedding error on the diagnostics' held-out trajectories (act only on a
  # gain larger than the model's typical error; needs objective=embedding_distance and diagnostics.enabled)
  stop_margin: 0.0
  # with the gate on, also ask the other head (the reward head when planning with the embedding distance, and the
  # reverse) about the chosen action, and stop when either expects no gain. auto: before the evaluation, run the
  # train goals with the check and without it (evaluation.episodes each, the same seeds) and keep it unless the mean
  # cost without it is strictly lower; the training, the collection and the diagnostics' closed loop use the check
  stop_check: false
  # abstain (an option, no preset sets it): after each round's diagnostics, act only if the planning head ranks what
  # actions did on the model's own imagined states, against the train goals, beyond the held-out set's noise: the lower
  # end of the 95% bootstrap interval of imagined/{distance,reward}_gain_spearman_train above 0; otherwise the stop
  # gate stops every evaluation episode before it acts (the No-op's cost). Needs the gate (stop_margin not null),
  # diagnostics.enabled and diagnostics.trajectories >= 4 (docs/learning.md, "The imagined rung")
  abstain: false

evaluation:
  episodes: 2                # closed-loop episodes on the test goals (paper: 100 trajectories)
  goal_split: test
  # cycle: episode i starts on goal i mod G of the split (every goal as often, within one; the seeds S + 1000 + i
  # as before). drawn: the env draws each episode's goal from its seeded generator, as every run before
  # 2026-12-24 did (at seeds 0, 1, 2 that put 8, 9 and 10 of 10 test episodes on the split's first goal);
  # checkpoints from before the key load with drawn, so their scripts replay the run's own episodes
  goal_order: cycle
  video: true
  compare_random: true       # also evaluate a uniform random policy on the same goals and seeds
  compare_oracle: true       # and iCEM on the true simulator where the task has a cheap model (synthetic_poke)

diagnostics:                 # per-round checks of every rung on held-out data (rungs.py)
  enabled: true
  trajectories: 2            # held-out random trajectories (never in the replay buffer)
  nerf_frames: 4             # held-out frames rendered for the NeRF check
  planner_episodes: 2        # closed-loop episodes on train and on test goals per round (0: off)
  samples: 1000              # bootstrap resamples over trajectories for the imagined rung's 95% intervals (with
                             # trajectories >= 4; 0: none); drawn from their own generator, so they change nothing else
  own_rng: false             # true: the diagnostics draw from a fork of torch's generator, so the first round trains
                             # the same model whatever their size and whether they run (tested); the MPC rounds
                             # after them still depend on them (the env's state after their episodes, the rungs the
                             # policy reads; preset=cpu_long sets it, docs/learning.md). false (the quickstart's
                             # and SyntheticPoke's figures): they advance the training's
                             # generator, so 8 held-out trajectories instead of 2 train another model from round 0
                             # on (Poke s0, the same round kept: 1.01x and 0.81x the No-op cost; docs/learning.md)

ppo:                         # method=ppo only (recipes/ppo): the PPO baseline, Stable-Baselines3's defaults
  total_frames: null         # env steps (null: DeformNet's data on this config, random + MPC trajectories)
  fixed_goal: null           # a train goal's name: train on that goal only (the paper's setting); null: all
  frames_per_batch: 2048     # SB3 n_steps (cut to the budget, whole episodes)
  minibatch_size: 64         # SB3 batch_size
  epochs: 10                 # SB3 n_epochs
  lr: 3.0e-4
  gamma: 0.99
  gae_lambda: 0.95
  clip_epsilon: 0.2
  entropy_coeff: 0.0         # SB3 ent_coef (TorchRL's ClipPPOLoss default: 0.01)
  critic_coeff: 0.5          # SB3 vf_coef (TorchRL: 1.0)
  loss_critic_type: l2       # SB3's MSE (TorchRL: smooth_l1)
  normalize_advantage: true  # SB3 normalises per minibatch (TorchRL: off)
  max_grad_norm: 0.5
  reward_scale: 100.0        # rewards (-cost, metres) x this, as dynamics.reward_scale
  embedding_dim: 64          # PointNet embedding of each cloud (current, goal)
  hidden_dim: 256            # MLP widths of the actor and the critic heads

dreamer:                     # method=dreamer_v2 only (recipes/dreamer_v2): V2's settings (Hafner et al. 2021, DMC),
                             # sized down for the CPU; the paper preset restores V2's sizes
  updates: 500               # world model + actor + critic updates after each collection (random, then every round)
  batch_size: 16             # whole trajectories per update
  embedding_dim: 64          # the multi-view CNN's embedding (the goal embedding too)
  cnn_channels: [16, 32, 64]  # V2: 48, 96, 192, 384 (depth 48)
  hidden_dim: 200            # MLP and RSSM widths (V2: 400 for the heads, 600 for the RSSM)
  belief_dim: 200            # GRU state h (V2: 600)
  num_categoricals: 16       # V2: 32 x 32
  num_classes: 16
  image_size: 32             # views decoded at this size (area-downsampled targets)
  decoder_depth: 16          # TorchRL DreamerV3ImageDecoder base channels
  decoder_mults: [1, 2, 4]
  kl_scale: 1.0              # V2 (DMC): 1.0
  kl_balance: 0.8            # V2: 0.8 on KL(sg(q) || p), 0.2 on KL(q || sg(p))
  free_nats: 1.0             # V2 (DMC): 1.0
  continue_scale: 1.0        # V2's discount head (the env terminates on success)
  reward_scale: 100.0        # rewards (-cost, metres) x this, as dynamics.reward_scale
  imagination_horizon: null  # null: env.max_steps (an episode; V2: 15)
  gamma: 0.99                # V2: 0.99
  lmbda: 0.95                # V2: 0.95
  actor_entropy: 1.0e-4      # V2 (DMC): 1e-4
  model_lr: 3.0e-4           # V2 (DMC): 3e-4, actor and critic 8e-5, Adam eps 1e-5, gradient clip 100
  actor_lr: 8.0e-5
  critic_lr: 8.0e-5
  grad_clip: 100.0
  slow_critic_every: 100     # V2: the slow critic copied every 100 updates
  log_every: 50

distributed:                 # torchrun --nproc-per-node=N (README "Scaling out"): DDP over the updates; the batch
                             # sizes above are global and must divide by N; rank 0 collects, logs and evaluates
  timeout_s: 7200            # how long the other ranks wait for rank 0 (collection, diagnostics) before failing

logger:
  backend: wandb             # wandb | csv | none
  mode: offline              # wandb mode: offline (default) | online
  project: deformnet-rl

hydra:
  run:
    dir: ${output_dir}/hydra
  job:
    chdir: false
