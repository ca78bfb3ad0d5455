# The curriculum of sweeps/curriculum-obstacles.yaml (3 nearest obstacles observed; 3 obstacles
# at penalties of -1, then at -10, then the paper's 10 obstacles at -10 for three stages of
# 20,000 episodes) with the learner that bootstraps from the mean of its twin critics
# (examples/mean_twin.py), seeds 1-4, to set beside that sweep's MATD3 and MADDPG trials
# (docs/results.md, "The mean of the twin critics"). The workers must import the example:
#   PYTHONPATH=examples flockrl sweep sweeps/curriculum-mean-twin.yaml --out sweeps/curriculum-mean-twin --max-concurrent 2
name: curriculum-mean-twin
algos: ["mean_twin:MeanTwin"]
seeds: [1, 2, 3, 4]
stages:
  - {name: soft3, n_obstacles: 3, penalty_value: 1.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
  - {name: paper10-more}
  - {name: paper10-more2}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
env: {observed_obstacles: 3}
evaluate: {episodes: 1000}
