# The nine-agent obstacle curriculum of sweeps/agents9-curriculum.yaml (3 nearest obstacles
# observed; 20,000 episodes with 3 obstacles at penalties of -1, then 20,000 with 3 at the
# paper's -10, then three times 20,000 with the paper's 10 at -10) with the learner that bootstraps from
# the mean of its twin critics (examples/mean_twin.py), seeds 1-3, to set beside that sweep's
# MATD3 trials. With five agents it was closer to unbiased and collided less through the same
# curriculum (docs/results.md, "The mean of the twin critics"). About 100 minutes per two seeds on
# the Zen 4 EPYC, two trials at a time. The workers must import the example:
#   PYTHONPATH=examples flockrl sweep sweeps/agents9-curriculum-mean-twin.yaml --out sweeps/agents9-curriculum-mean-twin --max-concurrent 2
name: agents9-curriculum-mean-twin
algos: ["mean_twin:MeanTwin"]
seeds: [1, 2, 3]
stages:
  - {name: soft3, n_obstacles: 3, penalty_value: 1.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
  - {name: paper10-more}  # 20,000 more with 10 obstacles, as MATD3's fourth stage
  - {name: paper10-more2}  # and 20,000 more (100,000 in all), as MATD3's fifth
env: {n_agents: 9, observed_obstacles: 3}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
