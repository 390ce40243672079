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
# The visual audit of the exploit (Table XX, Figs. 9-11, 13): nominal frames at 64 px after steps 25 and 50 (the
# ImageNet encoder embeds ~15 frames/s on one core here, so two frames per episode keep `make demo` short), embedded
# by the packaged ImageNet encoder (real pretrained features, offline) and by the frame-difference baseline. The fit
# set is the nominal episodes that HELD the goal (stable_success): on the toy the source criterion also counts the
# exploit's high-impulse crossing, so a fit set of source successes would put the exploit inside the manifold.
audit:
  encoder: efficientnet_lite0
  compare: [frame_diff]
  size: 64
  every: 25
  fit_success: stable_success
