# The until_success half of dags/horizon-pushcube.yaml: the same train cells, replays that stop each episode at its
# first success (docs/spec.md, "Replay settings").
study: horizon-pushcube-until-success
tasks: [PushCube-v1]
methods: [vanilla, pg]
seeds: [0, 1, 2]
budgets: [65536]
replay:
  families: [nominal, action_shift]
  episodes: 32
  horizon: until_success              # each episode ends at its first success
