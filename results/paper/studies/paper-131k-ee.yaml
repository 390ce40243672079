# Controller sensitivity (issue 12, item 7): the paper's main grid under end-effector control. The paper does not
# name its controller; pgsim's default is pd_joint_delta_pos, under which PullCube and PokeCube are not learned at
# 131k. Same methods, seeds, budget and replay as dags/paper-131k.yaml; only env.control_mode differs, so every
# cell is its own (the controller is in each cell id). "Does the claim survive a change of controller?":
#   pgsim run dags/paper-131k.yaml --store S && pgsim run dags/paper-131k-ee.yaml --store S
#   pgsim verdict --store S --study paper-131k --study paper-131k-ee --method pg
study: paper-131k-ee
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift, action_ood, friction_proxy, true_friction, restitution, geometry]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
env:
  control_mode: pd_ee_delta_pos
