# Tables XVIII-XIX: early-budget (65k) checkpoints for source-only vs visual-audit selection, replayed under the
# strict targets the selection tables use.
study: selection-65k
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [65536]
replay:
  families: [nominal, action_ood, friction_proxy]
  episodes: 20
