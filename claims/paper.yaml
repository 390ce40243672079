# The seed paper's results as claims (`pgsim claims`, schema/claims.py): each sentence of its Sec. IV-V and the
# table it rests on, with the paper's own figure beside it. Budgets are the paper's. Each claim is answered on the
# cells of the store that meet it, under each setting the store's runs differ in (the controller); one the store
# has no evidence for answers "missing" and names the study to run (`needs`). Where every compared method sits
# below `floor` (percent) the claim is "untestable" there: the task did not learn.
floor: 5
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
    text: The stable-final-state evaluator is all-zero for every task and cost form on the nominal replay
    where: Table XV
    paper: "0 stable successes on every task"
    metric: stable
    relation: all_zero
    families: [nominal]
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [pg, l1, energy]
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: pg-dr-underperforms-pg
    text: PG+DR does not combine the action penalty and randomization; it underperforms PG on all three tasks
    where: Sec. V, Table VII (central estimates)
    paper: "PG+DR 5.1 / 0.5 / 9.5 vs PG 28.6 / 16.6 / 14.0 (Push / Pull / Poke)"
    metric: shift_avg
    relation: greater
    evidence: central
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: pg
    b: pg+dr
    budget: 131072
    needs: dags/paper-131k.yaml

  - id: coefficient-changes-the-ranking
    text: The energy coefficient (0.02, 0.05, 0.10) materially changes energy's rank among the cost forms, per task
    where: Table VIII
    paper: "Push energy 4.5 / 66.2 / 59.5 among PG 28.6, L1 41.2"
    metric: shift_avg
    relation: rank_changes
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [energy@0.02, energy, energy@0.1]
    b: [pg, l1]
    budget: 131072
    needs: dags/energy-sweep.yaml

  - id: tuned-dr-does-not-explain-the-gains
    text: Mild and wide action-channel DR do not explain the best action-cost gains; L1 and energy beat both
    where: Table XXI (central estimates)
    paper: "tuned DR at most 13.5 (Push), 4.2 (Pull), 10.8 (Poke)"
    metric: shift_avg
    relation: greater
    evidence: central
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [l1, energy]
    b: ["dr(dr=0.9-1.1,n=0.02)", "dr(dr=0.6-1.4,n=0.1)"]
    budget: 131072
    needs: dags/dr-tuning.yaml

  - id: source-ranks-like-shift-262k
    text: At 262k source success ranks the methods as shifted and worst-shift success do on PushCube and PullCube
    where: Table XVI
    paper: "source-shift ρ 0.93, source-worst ρ 0.92 (Push); 0.93, 0.96 (Pull); Poke 0.31, 0.12"
    metric: source
    relation: rank_agreement
    against: [shift_avg, worst_shift]
    value: 0.8
    tasks: [PushCube-v1, PullCube-v1]
    a: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
    budget: 262144
    needs: dags/budget-262k.yaml

  - id: source-pick-is-the-oracle-262k
    text: At 262k the source-success pick is the oracle for shifted and worst-shift success on every task
    where: Table XVII
    paper: "regret 0.0 on every task and metric (Energy, L1, L1)"
    metric: source
    relation: oracle_pick
    against: [shift_avg, worst_shift]
    tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
    a: [vanilla, smooth, dr, pg, pg+dr, l1, energy]
    budget: 262144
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
    encoder: clip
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
    encoder: clip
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
    encoder: clip
    needs: dags/clip-reward.yaml
