name: ablation-quick
preset: quick
algos:
- matd3
seeds:
- 0
- 1
- 2
variants:
- {}
- per: false
- target_noise: 0.0
- policy_delay: 1
- action_reg: 0.0
- n_critics: 1
  target_noise: 0.0
  policy_delay: 1
train:
  tensorboard: false
evaluate:
  episodes: 500
