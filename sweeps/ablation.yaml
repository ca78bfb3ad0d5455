# MATD3 ablation: prioritized replay, target policy smoothing, policy delay (on/off each).
#   flockrl sweep sweeps/ablation.yaml --out sweeps/ablation
name: ablation
preset: paper-matd3
algos: [matd3]
seeds: [0, 1, 2]
grid:
  per: [true, false]
  target_noise: [0.2, 0.0]
  policy_delay: [2, 1]
train: {episodes: 30000}
evaluate: {episodes: 1000}
