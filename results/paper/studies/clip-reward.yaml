# Table XXII: the CLIP-reward stress baseline on PushCube. The frozen visual prior moved into the PPO reward:
# r_t - alpha x the visual cost of the env's frame (rendered every `stride` steps, held in between), alpha in
# {0.05, 0.1, 0.5}, against PG, vanilla, smoothness and DR at 131k. The manifold is the audit of the pg
# checkpoints' successful nominal episodes at 131,072 steps (an audit cell of this study, fit before any
# clip_reward cell trains). Three seeds, as the paper's CLIP-reward rows; the baselines' train cells are the very
# cells of dags/paper-131k.yaml for seeds 0-2 (ids hash content), so a store that ran it trains only the 9 visual
# runs. Each visual run renders and embeds ~13 frames per 100 env steps: see README, "CLIP-reward baseline", for
# its measured cost per step before running it.
#
# The encoder is the audit's. CLIP needs a local weights file (no model hub is reachable), so this study ships with
# the packaged ImageNet encoder and runs offline; for the paper's CLIP set `encoder: clip` and point
# $PGSIM_CLIP_CHECKPOINT (or audit.clip_checkpoint) at ViT-B-32 weights. The encoder is in every visual cell's id.
study: clip-reward
tasks: [PushCube-v1]
methods:
  - vanilla
  - smooth
  - dr
  - pg
  - {method: clip_reward, name: clip_reward@0.05, lambda: 0.05, stride: 10, manifold: {method: pg, budget: 131072}}
  - {method: clip_reward, name: clip_reward@0.1, lambda: 0.1, stride: 10, manifold: {method: pg, budget: 131072}}
  - {method: clip_reward, name: clip_reward@0.5, lambda: 0.5, stride: 10, manifold: {method: pg, budget: 131072}}
seeds: [0, 1, 2]
budgets: [131072]
replay:
  families: [nominal, action_shift]   # Table XXII: source (nominal) success, shift average and worst variant
  episodes: 32        # per variant, as the other paper studies (Table VII's 1/160 granularity)
audit:
  encoder: efficientnet_lite0
  fit_methods: [pg]   # the study's own audit scores every checkpoint against the same fit set as the reward
