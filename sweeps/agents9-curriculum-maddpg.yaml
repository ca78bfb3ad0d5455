# MADDPG through the nine-agent obstacle curriculum of sweeps/agents9-curriculum.yaml (3 nearest
# obstacles observed; 20,000 episodes with 3 obstacles at penalties of -1, then 20,000 with 3 at
# the paper's -10, then three times 20,000 with the paper's 10 at -10), at the paper's hyper-parameters
# (preset paper-maddpg's algorithm), seeds 1-3, to set beside that sweep's MATD3 trials: the
# paper's comparison with nine agents. About 80 minutes per two seeds on the Zen 4 EPYC, two
# trials at a time.
#   flockrl sweep sweeps/agents9-curriculum-maddpg.yaml --out sweeps/agents9-curriculum-maddpg --max-concurrent 2
name: agents9-curriculum-maddpg
algos: [maddpg]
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
