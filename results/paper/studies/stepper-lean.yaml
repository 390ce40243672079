# The lean stepper's training-quality check (issue 18, item 4): PushCube vanilla and pg, seeds 0-4, 131k, nominal +
# action-shift replay, stepped by the lean stepper.
# dags/stepper-maniskill.yaml is the same grid under the other stepper.
#   pgsim run dags/stepper-maniskill.yaml --store S && pgsim run dags/stepper-lean.yaml --store S
#   pgsim tables --store S --study stepper-maniskill --only VII; pgsim tables --store S --study stepper-lean --only VII
study: stepper-lean
tasks: [PushCube-v1]
methods: [vanilla, pg]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
env:
  stepper: lean
replay:
  families: [nominal, action_shift]
  episodes: 32
