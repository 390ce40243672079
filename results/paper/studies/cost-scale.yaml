# What eq. (1)'s cost scale does (docs/spec.md, "Cost scale"): energy and l1 at lambda 0.05 under cost_scale step (pgsim's
# default, lambda * c(a_t) every step, what reproduces the paper's PushCube numbers) and episode_mean (eq. (1) read
# literally, lambda * T^-1 sum_t c(a_t) per episode, delivered as lambda * c(a_t) / T every step: a 50x weaker
# per-step cost at T = 50), with vanilla as the no-cost reference. The tables name the episode_mean runs
# energy@episode_mean and l1@episode_mean. The vanilla, energy and l1 runs are the train cells of
# dags/paper-131k-pushcube.yaml (ids hash content), and so are their replays (the same families at 32 episodes): a
# store that ran it trains and replays only the 10 episode_mean runs.
study: cost-scale
tasks: [PushCube-v1]
methods:
  - vanilla
  - energy
  - {method: energy, cost_scale: episode_mean}
  - l1
  - {method: l1, cost_scale: episode_mean}
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift]   # source success, shift average and worst variant (Table VII's columns)
  episodes: 32                        # per variant: Table VII's 1/160 granularity over five seeds
