# MATD3 against the same learner bootstrapping from the mean of its twin critics
# (examples/mean_twin.py), without obstacles, where MATD3 learns the task, at the paper's
# hyper-parameters, 20,000 episodes, seeds 1-4 (docs/results.md, "The mean of the twin
# critics"). The workers must import the example: run it with PYTHONPATH=examples.
#   PYTHONPATH=examples flockrl sweep sweeps/mean-twin.yaml --out sweeps/mean-twin --max-concurrent 2
name: mean-twin
algos: [matd3, "mean_twin:MeanTwin"]
seeds: [1, 2, 3, 4]
env: {n_obstacles: 0}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
