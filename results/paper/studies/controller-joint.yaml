# Controller sensitivity, the small version (issue 12, item 7): PushCube and PullCube, vanilla / energy / pg,
# 3 seeds, 131k, under the default joint-space controller. dags/controller-ee.yaml is the same grid under
# end-effector control. Every cell is one of dags/paper-131k.yaml's (resp. paper-131k-ee's): the pool shares them.
#   pgsim run dags/controller-joint.yaml --store S && pgsim run dags/controller-ee.yaml --store S
#   pgsim verdict --store S --method pg --baselines vanilla,energy --study controller-joint --study controller-ee
study: controller-joint
tasks: [PushCube-v1, PullCube-v1]
methods: [vanilla, energy, pg]
seeds: [0, 1, 2]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32
