name: curriculum-mean-twin
algos:
- mean_twin:MeanTwin
seeds:
- 1
- 2
- 3
- 4
stages:
- name: soft3
  n_obstacles: 3
  penalty_value: 1.0
- name: paper3
  n_obstacles: 3
- name: paper10
- name: paper10-more
- name: paper10-more2
train:
  episodes: 20000
  num_envs: 100
  tensorboard: false
env:
  observed_obstacles: 3
evaluate:
  episodes: 1000
