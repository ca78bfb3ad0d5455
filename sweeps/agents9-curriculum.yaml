# Nine agents through the five stages of the obstacle curriculum of
# sweeps/curriculum-obstacles.yaml, which brought five agents into formation at the goal past
# the paper's ten obstacles: the 3 nearest obstacles observed; 20,000 episodes with 3 obstacles
# at penalties of -1, then 20,000 with 3 at the paper's -10, then 20,000 with the paper's 10
# at -10, and twice 20,000 more with 10, each stage from the previous stage's learner. MATD3 at the
# paper's hyper-parameters, own networks, seeds 1-3 (docs/results.md, "Nine agents through
# the obstacle curriculum"). In one stage, nine agents with ten obstacles stop about a kilometre short
# (sweeps/agents9-obstacles.yaml). About 95 minutes per two seeds on the Zen 4 EPYC, two trials at a time.
#   flockrl sweep sweeps/agents9-curriculum.yaml --out sweeps/agents9-curriculum --max-concurrent 2
name: agents9-curriculum
algos: [matd3]
seeds: [1, 2, 3]
stages:
  - {name: soft3, n_obstacles: 3, penalty_value: 1.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
  - {name: paper10-more}  # 20,000 more with 10 obstacles: do the hits fall, as with five agents?
  - {name: paper10-more2}  # and 20,000 more (100,000 in all): do they keep falling?
env: {n_agents: 9, observed_obstacles: 3}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
