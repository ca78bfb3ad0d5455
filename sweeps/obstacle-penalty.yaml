# Why does MATD3 stop travelling once there are obstacles (sweeps/obstacles.yaml)? Three
# obstacles, the paper's hyper-parameters, 20,000 episodes, seeds 1-2, with the obstacle
# penalty switched off (the obstacles are still observed), with the proportional ("linear")
# penalties instead of the constant -10 per violation, and with constant penalties of -3 and -1
# (penalty_value applies to collisions and lost links too). The reference runs with the
# default penalty are the n_obstacles=3 MATD3 trials of sweeps/obstacles.yaml.
# About 20 minutes here, two trials at a time.
#   flockrl sweep sweeps/obstacle-penalty.yaml --out sweeps/obstacle-penalty --max-concurrent 2
name: obstacle-penalty
algos: [matd3]  # TrainConfig defaults, which are the paper's settings, as in sweeps/obstacles.yaml
seeds: [1, 2]
variants:
  - {w_obstacle: 0.0}
  - {penalty: linear}
  - {penalty_value: 3.0}
  - {penalty_value: 1.0}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
env: {n_obstacles: 3}
evaluate: {episodes: 1000}
