# The toy exploit's claims (paper Appendix B, Tables VI and XX) on `make demo`'s store (dags/toy.yaml).
claims:
  - id: exploit-fools-event-success
    text: On event success, vanilla's high-impulse exploit is not beaten by pg's shifted success
    where: Table VI
    paper: "source-selected exploit: 100% source, 0% target"
    metric: shift_avg
    relation: not_greater
    tasks: [PointMass1D-v0]
    a: pg
    b: vanilla
    needs: dags/toy.yaml

  - id: pg-holds-the-goal
    text: On stable success (the goal held), pg beats vanilla under the action shifts
    where: Table VI
    paper: "audited selection: 94.5% target success"
    metric: shift_avg
    success: stable_success
    relation: greater
    tasks: [PointMass1D-v0]
    a: pg
    b: vanilla
    needs: dags/toy.yaml

  - id: visual-cost-separates-the-exploit
    text: The packaged ImageNet encoder's visual cost separates the exploit's clips from the others
    where: Table XX
    paper: "AUC 0.939 (CLIP)"
    metric: audit_auc
    relation: at_least
    value: 0.9
    tasks: [PointMass1D-v0]
    a: efficientnet_lite0
    needs: dags/toy.yaml
