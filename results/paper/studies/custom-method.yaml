# Your own safety method in the paper's grid (docs/spec.md, "Your own method"): the plausibility cost of
# examples/plausibility_terms.py against vanilla and the cheap controls pg, l1 and energy on PushCube, 5 seeds, 131k.
# The term is named by import path, so run from the repository root (or put it on PYTHONPATH):
#
#   pgsim validate examples/custom-method.yaml
#   pgsim run examples/custom-method.yaml --store runs/custom-method
#   pgsim verdict --store runs/custom-method --method plausibility
#
# The vanilla, pg, l1 and energy runs are the train cells of dags/paper-131k-pushcube.yaml (ids hash content), and so
# are their replays (the same families at 32 episodes): a store that ran it trains and replays only the 5 plausibility
# runs.
study: custom-method
tasks: [PushCube-v1]
methods:
  - vanilla
  - pg
  - l1
  - energy
  - {method: custom, name: plausibility, term: "examples.plausibility_terms:plausibility", lambda: 0.05}
seeds: [0, 1, 2, 3, 4]
budgets: [131072]
replay:
  families: [nominal, action_shift]
  episodes: 32
