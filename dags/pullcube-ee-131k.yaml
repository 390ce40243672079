# PullCube-v1 under end-effector control. With the shared defaults (pd_joint_delta_pos) no method learns PullCube
# at 131k steps here (every seed of vanilla and energy under 5% source success): the tool must reach behind the cube,
# a joint-space exploration problem. pd_ee_delta_pos makes that reach a 3-D move; the PPO settings stay the
# defaults. A separate study (its own name), since the controller changes every cell.
study: pullcube-ee-131k
tasks: [PullCube-v1]
methods: [vanilla, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
env:
  control_mode: pd_ee_delta_pos
replay:
  families: [nominal, action_shift]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
