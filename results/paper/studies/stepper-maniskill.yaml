# The lean stepper's training check at scale (issue 18, item 4): PushCube vanilla and pg, seeds 0-4, 131k, nominal +
# action-shift replay, stepped by ManiSkill's own env.step(). dags/stepper-lean.yaml is the same grid under the other
# stepper: the same cell ids (the stepper is not part of an id), so run the two into two stores and compare what
# they committed (checkpoint digests, rows):
#   pgsim run dags/stepper-maniskill.yaml --store A && pgsim run dags/stepper-lean.yaml --store B
#   python scripts/compare_stores.py A B
study: stepper-maniskill
tasks: [PushCube-v1]
methods: [vanilla, pg]
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
env:
  stepper: maniskill
replay:
  families: [nominal, action_shift]
  episodes: 32
