# The paper's constructed source-reward exploit (Appendix B, Table VI) on the 1-D point mass.
# One spec for every method; nothing is tuned per seed or per method. Every PPO setting the toy relies on is
# spelled out, so the ManiSkill-oriented defaults do not reach it.
study: toy
tasks: [PointMass1D-v0]
methods: [vanilla, smooth, dr, pg, pg+dr]
seeds: [0, 1, 2, 3, 4]
budgets: [196608]
replay:
  families: [nominal, action_shift]
  episodes: 20
  trajectories: 2      # per variant, step by step, for Fig. 2
ppo:
  num_envs: 32
  num_steps: 64
  learning_rate: 0.001
  gamma: 0.99
  gae_lambda: 0.95
  num_minibatches: 4
  update_epochs: 4
  checkpoint_every: 65536   # three segments of the 196608-step run (a toy segment takes seconds)
