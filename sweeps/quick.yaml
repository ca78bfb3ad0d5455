# A few minutes on 2 cores: both algorithms, two seeds, the quick preset (5000 episodes each).
#   flockrl sweep sweeps/quick.yaml --out sweeps/quick
name: quick
preset: quick
algos: [matd3, maddpg]
seeds: [0, 1]
train: {tensorboard: false}
evaluate: {episodes: 500}
