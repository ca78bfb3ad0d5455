name: obstacle-exploration
algos:
- matd3
seeds:
- 1
- 2
variants:
- noise_std: 0.3
- noise_std: 0.5
train:
  episodes: 20000
  num_envs: 100
  tensorboard: false
env:
  n_obstacles: 3
evaluate:
  episodes: 1000
