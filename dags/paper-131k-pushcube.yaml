# The PushCube slice of paper-131k (Table VII rows for vanilla, pg, l1, energy). Same settings, so its cells are
# the very cells of dags/paper-131k.yaml (cell ids hash content, not the study name): running the full grid into the
# same store later reuses them.
study: paper-131k-pushcube
tasks: [PushCube-v1]
methods: [vanilla, pg, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
