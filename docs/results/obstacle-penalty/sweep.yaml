name: obstacle-penalty
algos:
- matd3
seeds:
- 1
- 2
variants:
- w_obstacle: 0.0
- penalty: linear
- penalty_value: 3.0
- penalty_value: 1.0
train:
  episodes: 20000
  num_envs: 100
  tensorboard: false
env:
  n_obstacles: 3
evaluate:
  episodes: 1000
