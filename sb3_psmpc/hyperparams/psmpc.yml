# PSMPC hyperparameters in RL Zoo format, tuned for speed on a 2-core CPU (see docs/benchmarks.md).
# The class defaults are PETS' (5 x 4x200 SiLU, population 500, 50 elites, 5 iterations, horizon 30,
# 20 particles); these entries trade planner size for wall-clock at the budgets of the benchmarks.
# planning_dtype: the class default "auto" plans in bf16 on a CPU with AMX or AVX512-BF16 (fp32 elsewhere).
# Entries whose documented results were measured in fp32 and not re-run in bf16 pin float32, so that they
# reproduce them.
Pendulum-v1:
  n_timesteps: 2000
  policy: MlpPolicy
  ensemble_size: 5
  horizon: 20
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 200
  train_freq: 1
  model_epochs: 40
  batch_size: 128
  policy_kwargs:
    net_arch: [128, 128, 128]

MountainCarContinuous-v0:
  n_timesteps: 5000
  policy: MlpPolicy
  horizon: 30
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 999
  model_epochs: 40
  batch_size: 128
  policy_kwargs:
    net_arch: [128, 128, 128]

InvertedPendulum-v5:
  n_timesteps: 3000
  policy: MlpPolicy
  # The env's reward is flat (1 per upright step): plan with a small cart-centring term (see rewards.py).
  reward_fn: inverted_pendulum_centered
  # Raw-delta model: with standardised deltas the pole fell in every evaluation (seed 0: 53 at 1,500 and 81 at
  # 3,000 steps, 1000 with raw deltas; docs/benchmarks.md). Why is not established: the standardised fit predicts
  # ~2x the velocity deltas' one-step error as noise (benchmarks/model_calibration.py).
  standardize_targets: false
  # Horizon 15 can let an accurate model plan the cart onto its rail; horizon 30 with a cart-velocity term rescued
  # two such models but scored 1000/1000/490 on a fresh 3-seed sweep, against 1000/1000/1000 for this config
  # (docs/benchmarks.md, fourth session), so this config stays.
  horizon: 15
  # fp32, not the "auto" default (bf16 on AMX/AVX512-BF16 CPUs): bf16 planning scored 575/1000/484 at 3,000
  # steps against fp32's 1000/1000/1000, and on a trained IP model it moves the chosen action by half the
  # planner's own seed noise, the most of any env checked (docs/benchmarks.md, sixth session).
  planning_dtype: float32
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 200
  train_freq: 1
  model_epochs: 40
  batch_size: 128
  # The warm start is kept: planning afresh every step (policy_kwargs warm_start: false) met 950 on 2 of 3 seeds
  # against 1 of 3 with it (fifteenth session), one seed dropping to 220 (docs/benchmarks.md, sixteenth session).
  policy_kwargs:
    net_arch: [128, 128, 128]
  # Each plan also pays the LQR cost-to-go of the state it ends in, from the model's own linearisation about the
  # upright, centred cart: without it a 15-step plan may leave the cart running at its rail, and 3,000-step runs
  # balanced on 1-2 of 3 seeds (fifteenth to seventeenth sessions); with it seeds 0-5 scored 1000
  # (docs/benchmarks.md, "Sample efficiency", eighteenth session).
  terminal_cost: inverted_pendulum_lqr

Reacher-v5:
  n_timesteps: 5000
  policy: MlpPolicy
  horizon: 15
  # Population, not the model, limited Reacher: the same 2.5k-step model scored -6.3 with 200/20 and -4.5 with
  # 400/40 candidates/elites (docs/benchmarks.md).
  population_size: 400
  num_elites: 40
  cem_iterations: 3
  num_particles: 5
  learning_starts: 250
  train_freq: 2
  model_epochs: 40
  batch_size: 128
  policy_kwargs:
    net_arch: [200, 200, 200]

Pusher-v5:
  n_timesteps: 10000
  policy: MlpPolicy
  # Plan to push: the tip is drawn to a point behind the object (rewards.py), and 5 CEM iterations, the smallest
  # planner whose perfect-model ceiling passed SAC at 100k (benchmarks/oracle_planner.py). 3 seeds: -41.85 at 10k
  # in bf16, SAC -40.15 at 100k (docs/benchmarks.md, sixth session); the env's reward with 3 iterations: -42.0.
  reward_fn: pusher_behind
  horizon: 20
  population_size: 300
  num_elites: 30
  cem_iterations: 5
  num_particles: 5
  learning_starts: 500
  train_freq: 2
  model_epochs: 40
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200]
    # The goal (obs 20-22) is the same point in every episode: the planner copies it instead of predicting it.
    # 3 seeds with it: -40.70 / -39.58 / -39.06 at 10k (docs/benchmarks.md, twenty-fifth session); with the model's
    # constant-dims fix (twenty-sixth): -41.49 / -39.64 / -41.85; fp32 on Zen 3 (thirty-second/third): -48.24 / -39.82 / -41.03;
    # refits keeping each member's best trained epoch (thirty-fifth): seed 0 -39.42 at 5k (-45.70 before), -42.14 at 10k.
    frozen_obs_dims: [20, 21, 22]

HalfCheetah-v5:
  n_timesteps: 50000
  policy: MlpPolicy
  # Plans in the default (bf16 here), unlike the arm entry: its documented runs were fp32, but the
  # 50k target needs the speed (0.088 vs 0.174 s per action, 1 thread) and on a trained 20k model bf16 moved the
  # chosen action by 1/7 of the planner's own seed noise (docs/benchmarks.md, sixth session). Not re-run in bf16.
  # CEM of this size scores 1,959 with a perfect model (benchmarks/oracle_planner.py), below PETS' 4,200 at 50k;
  # optimizer: icem at the same size scores 5,290-6,709 there, but PSMPC with it scored 700 / 650 at 20k against
  # CEM's 713 / 1049 (seeds 0 / 1), and 1,085 at 50k (seed 0) against CEM's 1,434, so CEM stays (docs/paper.md,
  # HalfCheetah, twelfth and thirteenth sessions).
  horizon: 15
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 1000
  train_freq: 1
  model_epochs: 20
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200, 200]

Hopper-v5:
  n_timesteps: 50000
  policy: MlpPolicy
  horizon: 15
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 1000
  model_epochs: 20
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200, 200]

Walker2d-v5:
  n_timesteps: 50000
  policy: MlpPolicy
  horizon: 15
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 1000
  model_epochs: 20
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200, 200]

Swimmer-v5:
  n_timesteps: 20000
  policy: MlpPolicy
  horizon: 20
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 1000
  model_epochs: 20
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200]

sb3_psmpc/Arm7DoFReach-v0:
  n_timesteps: 15000
  policy: MlpPolicy
  planning_dtype: float32  # results in docs/ are fp32 runs
  horizon: 15
  population_size: 200
  num_elites: 20
  cem_iterations: 3
  num_particles: 5
  learning_starts: 300
  train_freq: 1
  model_epochs: 40
  batch_size: 256
  policy_kwargs:
    net_arch: [200, 200, 200]
    # The goal (obs 0-2) is constant within an episode: the planner copies it instead of predicting it.
    frozen_obs_dims: [0, 1, 2]
    # With distill=True: the actor also sees the fingertip's offset from the goal (forward kinematics), without
    # which it generalised poorly to new goals (docs/benchmarks.md, "Distillation", twenty-third session).
    actor_features: arm_fingertip_to_goal
