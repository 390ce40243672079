# Issue 12 item 3, side by side with dags/horizon-pushcube-until-success.yaml (docs/spec.md, "Replay settings"): a small
# PushCube store, pg and vanilla, 3 seeds, 65,536 steps, nominal + action_shift, episodes over the full horizon.
# The two studies differ only in replay.horizon, so they share every train cell (a train id holds no replay settings).
study: horizon-pushcube
tasks: [PushCube-v1]
methods: [vanilla, pg]
seeds: [0, 1, 2]
budgets: [65536]
replay:
  families: [nominal, action_shift]
  episodes: 32
