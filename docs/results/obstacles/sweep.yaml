name: obstacles
algos:
- matd3
- maddpg
seeds:
- 1
- 2
grid:
  n_obstacles:
  - 0
  - 3
  - 10
train:
  episodes: 20000
  num_envs: 100
  tensorboard: false
evaluate:
  episodes: 1000
