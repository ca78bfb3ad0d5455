# Is it exploration? MATD3 with three obstacles and the paper's constant -10 penalty stays
# 1.2 km from its slots after 20,000 episodes (sweeps/obstacles.yaml), while without the penalty
# it flies to the goal (sweeps/obstacle-penalty.yaml). Here the exploration noise is raised
# from sigma 0.1 to 0.3 and 0.5, everything else as in the n_obstacles=3 MATD3 trials of
# sweeps/obstacles.yaml. About 10 minutes here, two trials at a time.
#   flockrl sweep sweeps/obstacle-exploration.yaml --out sweeps/obstacle-exploration --max-concurrent 2
name: obstacle-exploration
algos: [matd3]  # TrainConfig defaults, which are the paper's settings, as in sweeps/obstacles.yaml
seeds: [1, 2]
variants:
  - {noise_std: 0.3}
  - {noise_std: 0.5}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
env: {n_obstacles: 3}
evaluate: {episodes: 1000}
