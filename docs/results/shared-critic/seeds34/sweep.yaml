name: shared-critic-seeds34
preset: paper-matd3
algos:
- matd3
seeds:
- 3
- 4
variants:
- own_first: true
  num_units: 128
- share_params: false
env:
  n_agents: 5
  n_obstacles: 0
train:
  episodes: 20000
  num_envs: 100
  share_params: true
  tensorboard: false
evaluate:
  episodes: 1000
