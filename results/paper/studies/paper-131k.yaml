# The paper's main grid (Tables I-III, VII, IX-XV): three tasks, seven methods, five seeds, 131,072 steps,
# every checkpoint replayed under the ordinary action-shift evaluator and every strict family.
study: paper-131k
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift, action_ood, friction_proxy, true_friction, restitution, geometry]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
