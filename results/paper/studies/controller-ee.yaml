# Controller sensitivity, the small version (issue 12, item 7): PushCube and PullCube, vanilla / energy / pg,
# 3 seeds, 131k, under end-effector control (pd_ee_delta_pos). dags/controller-joint.yaml is the same grid under
# the default joint-space controller. Every cell is one of dags/paper-131k.yaml's (resp. paper-131k-ee's): the pool shares them.
#   pgsim run dags/controller-joint.yaml --store S && pgsim run dags/controller-ee.yaml --store S
#   pgsim verdict --store S --method pg --baselines vanilla,energy --study controller-joint --study controller-ee
study: controller-ee
tasks: [PushCube-v1, PullCube-v1]
methods: [vanilla, energy, pg]
seeds: [0, 1, 2]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32
env:
  control_mode: pd_ee_delta_pos
