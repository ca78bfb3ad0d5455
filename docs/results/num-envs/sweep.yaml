name: num-envs
preset: paper-matd3
algos:
- matd3
seeds:
- 1
- 2
- 3
variants:
- num_envs: 100
train:
  episodes: 10000
  tensorboard: false
evaluate:
  episodes: 1000
