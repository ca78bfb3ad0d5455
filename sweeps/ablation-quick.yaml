# A quick MATD3 ablation, one factor at a time: each variant turns off one of MATD3's
# ingredients (prioritized replay, target policy smoothing, the policy delay, the actors'
# action regulariser), and MADDPG (smoothing and delay off, a single critic) is the reference.
# Quick preset: 5000 episodes per run, 3 seeds; about an hour of one core here.
#   flockrl sweep sweeps/ablation-quick.yaml --out sweeps/ablation-quick --max-concurrent 1
name: ablation-quick
preset: quick
algos: [matd3]
seeds: [0, 1, 2]
variants:
  - {}
  - {per: false}
  - {target_noise: 0.0}
  - {policy_delay: 1}
  - {action_reg: 0.0}
  - {n_critics: 1, target_noise: 0.0, policy_delay: 1}
train: {tensorboard: false}
evaluate: {episodes: 500}
