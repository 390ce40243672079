# Every ManiSkill task, two methods, two seeds, a tiny budget, every replay family: the pipeline end to end in
# minutes on two cores. Numbers from it mean nothing; that it runs means everything downstream can.
study: smoke
tasks: [PushCube-v1, PullCube-v1, PokeCube-v1]
methods: [vanilla, energy]
seeds: [0, 1]
budgets: [1024]
replay:
  families: [nominal, action_shift, action_ood, friction_proxy, true_friction, restitution, geometry]
  episodes: 2
  trajectories: 1
ppo:
  num_envs: 4
  num_steps: 64
  num_minibatches: 4
  update_epochs: 2
  checkpoint_every: 1024   # one segment per run
