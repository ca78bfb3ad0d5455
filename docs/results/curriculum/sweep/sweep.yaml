name: curriculum
algos:
- matd3
seeds:
- 1
- 2
stages:
- name: soft
  penalty_value: 1.0
- name: paper
- name: paper-more
train:
  episodes: 20000
  num_envs: 100
  tensorboard: false
evaluate:
  episodes: 1000
