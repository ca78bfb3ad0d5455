name: quick
preset: quick
algos:
- matd3
- maddpg
seeds:
- 0
- 1
train:
  tensorboard: false
evaluate:
  episodes: 500
