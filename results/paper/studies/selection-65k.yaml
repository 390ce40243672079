# Tables XVIII-XIX: early-budget (65k) checkpoints for source-only vs visual-audit selection, replayed under the
# strict targets the selection tables use.
study: selection-65k
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
seeds: [0, 1, 2, 3, 4]
budgets: [65536]
replay:
  families: [nominal, nominal_heldout, action_ood, friction_proxy]   # nominal_heldout: the nominal target on its own draws
  episodes: 32                        # per variant: the 1/160 granularity of Tables VII and XXI over five seeds
# The visual audit (Sec. III): every nominal frame at 128 px, every 10th step, embedded by the frozen encoder and
# scored against the manifold of the successful nominal episodes of all seven methods' 65k checkpoints.
# CLIP needs a local weights file (no model hub is reachable): the study ships with the packaged ImageNet encoder
# and the frame-difference baseline beside it (Table XX); for the paper's CLIP set `encoder: clip` and point
# $PGSIM_CLIP_CHECKPOINT at ViT-B-32 weights (the encoder and its weights' sha256 are in every audited cell's id).
audit:
  encoder: efficientnet_lite0
  compare: [frame_diff]
  selection:
    # The candidate pool of Tables XVIII-XIX. The paper's picks only ever name vanilla, smooth and PG, which reads
    # as a pool of those three; pgsim makes that explicit. All seven methods still train, replay and form the fit
    # set; `pool: null` lets the selectors choose among all of them.
    pool: [vanilla, smooth, pg]
    alpha: 0.05
