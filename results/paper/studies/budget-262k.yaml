# Tables XVI-XVII / Fig. 7-8: the same grid at 262k steps. The 131k checkpoint of each run is cut too (one run per
# task, method and seed), so 131k-vs-262k comparisons come from the same training runs.
study: budget-262k
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [131072, 262144]
replay:
  families: [nominal, action_shift, action_ood, friction_proxy, true_friction, restitution, geometry]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
