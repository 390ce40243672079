# Table VIII / Fig. 3: the action-cost coefficient and family check on the 131k action-shift grid; a study of its
# own, so pg, l1 and energy@0.05 are rerun here and the sweep is self-contained.
study: energy-sweep
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods:
  - pg
  - l1
  - {method: energy, lambda: 0.02}
  - energy
  - {method: energy, lambda: 0.10}
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
