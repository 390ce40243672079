# Table XXI: tuned action-channel domain randomization at the same 131k budget, mild and wide.
study: dr-tuning
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods:
  - {method: dr, dr: {scale: [0.9, 1.1], noise: 0.02}}
  - {method: dr, dr: {scale: [0.6, 1.4], noise: 0.1}}
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
