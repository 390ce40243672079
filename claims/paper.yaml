# The seed paper's results as claims (`pgsim claims`, schema/claims.py): each sentence of its Sec. IV-V and the
# table it rests on, with the paper's own figure beside it. Budgets are the paper's; a claim whose study is not in
# the store answers "missing" and names the study to run (`needs`).
claims:
  - id: energy-beats-pg-pushcube
    text: Squared energy beats the PG action norm on PushCube shifted success
    where: Tables I and X
    paper: "+37.6 [+5.2, +68.6]"
    metric: shift_avg
    relation: greater
    tasks: [PushCube-v1]
    a: energy
    b: pg
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: action-costs-beat-original-baselines
    text: Every action cost (PG norm, L1, energy) beats vanilla PPO, smoothness and DR on shifted success, per task
    where: Table VII (central estimates)
    paper: "lowest cost form 13.8 (Poke energy) vs highest original 11.1 (Poke smooth)"
    metric: shift_avg
    relation: greater
    evidence: central
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [pg, l1, energy]
    b: [vanilla, smooth, dr]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: l1-best-pull-poke
    text: Action L1, not squared energy, has the best central shifted success on PullCube and PokeCube
    where: Table II
    paper: "Pull 51.5 vs 36.0 (energy); Poke 22.0 vs 14.0 (PG)"
    metric: shift_avg
    relation: best
    tasks: [PullCube-v1, PokeCube-v1]
    a: l1
    b: [pg, energy]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: energy-wins-pushcube-strict
    text: Energy wins 5 of the 6 strict replay families on PushCube among the three cost forms
    where: Table III
    paper: "5/6"
    metric: strict
    relation: wins
    k: 5
    tasks: [PushCube-v1]
    a: energy
    b: [pg, l1]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: l1-wins-pullcube-strict
    text: L1 wins 5 of the 6 strict replay families on PullCube among the three cost forms
    where: Table III
    paper: "5/6"
    metric: strict
    relation: wins
    k: 5
    tasks: [PullCube-v1]
    a: l1
    b: [pg, energy]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: stable-evaluator-all-zero
    text: The stable-final-state evaluator is all-zero for every task and cost form
    where: Table XV
    paper: "0 stable successes on every task"
    metric: stable
    relation: all_zero
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [pg, l1, energy]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: ranking-kept-at-262k
    text: The 262k budget keeps the 131k top method by shifted success on every task
    where: Table XVI
    paper: "top: Energy (Push), L1 (Pull), L1 (Poke) at 262k"
    metric: shift_avg
    relation: same_top
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
    budgets: [131072, 262144]
    needs: dags/budget-262k.yaml

  - id: combined-selector-improves-4-of-9
    text: At 65k the combined source-plus-visual selector improves on source-only regret in 4 of the 9 strict targets
    where: Table XVIII
    paper: "4 of 9 (ties 3, loses 2)"
    metric: selector_regret
    relation: wins
    k: 4
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: combined
    b: source
    budget: 65536
    needs: dags/selection-65k.yaml

  - id: clip-separates-the-exploit
    text: The frozen-CLIP visual cost separates the constructed exploit's clips from the others
    where: Table XX
    paper: "AUC 0.939 (frame difference 0.762)"
    metric: audit_auc
    relation: at_least
    value: 0.9
    tasks: [pooled]
    a: clip
    needs: a study audited with encoder clip (a local CLIP checkpoint, PGSIM_CLIP_CHECKPOINT)

  - id: clip-reward-does-not-beat-pg
    text: The trained CLIP-reward baseline does not beat PG on PushCube shifted success
    where: Table XXII
    paper: "-30.6 [-76.2, -6.2] (alpha 0.05)"
    metric: shift_avg
    relation: not_greater
    tasks: [PushCube-v1]
    a: [clip_reward@0.05, clip_reward@0.1, clip_reward@0.5]
    b: pg
    budget: 131072
    needs: dags/clip-reward.yaml
