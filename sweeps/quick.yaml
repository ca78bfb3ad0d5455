# A few minutes on 2 cores: both algorithms, two seeds, a short budget.
#   flockrl sweep sweeps/quick.yaml --out sweeps/quick
name: quick
preset: quick
algos: [matd3, maddpg]
seeds: [0, 1]
train: {episodes: 1500, checkpoint_every: 500, tensorboard: false}
evaluate: {episodes: 200}
