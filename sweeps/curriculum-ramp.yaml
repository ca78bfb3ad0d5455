# sweeps/curriculum.yaml with a gentler ramp: -1, then -3, then the paper's -10 (20,000 episodes
# each, seeds 1-2, ten obstacles), against -1, -10, -10 there: the same 60,000 episodes.
# About 20 minutes here, two trials at a time.
#   flockrl sweep sweeps/curriculum-ramp.yaml --out sweeps/curriculum-ramp --max-concurrent 2
name: curriculum-ramp
algos: [matd3]
seeds: [1, 2]
stages:
  - {name: soft, penalty_value: 1.0}
  - {name: mid, penalty_value: 3.0}
  - {name: paper}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
