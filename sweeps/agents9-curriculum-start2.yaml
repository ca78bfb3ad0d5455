# The nine-agent obstacle curriculum of sweeps/agents9-curriculum.yaml with its first stage at a
# penalty of -2, between the -1 start (which reaches the slots by pushing through obstacles)
# and the -3 start of sweeps/agents9-curriculum-start3.yaml (half the hits, and no flock at the
# goal): 20,000 episodes with 3 obstacles at -2, then 20,000 with 3 at the paper's -10, then
# three times 20,000 with the paper's 10 at -10 (3 nearest obstacles observed; 100,000 in all,
# the five stages of the -1 curriculum). MATD3 at the paper's hyper-parameters, seeds 1-4
# (3-4 added a session later: rerun into the same --out, only the new trials run; see
# docs/results.md, "A first stage at -2"). 21-28 minutes per trial, two at a time, on the
# 2-core Zen 2 EPYC. A sixth stage (paper10-more3, 120,000 episodes in all) was appended in a
# later session: 28-31 minutes per trial.
#   flockrl sweep sweeps/agents9-curriculum-start2.yaml --out sweeps/agents9-curriculum-start2 --max-concurrent 2
name: agents9-curriculum-start2
algos: [matd3]
seeds: [1, 2, 3, 4]
stages:
  - {name: mid2, n_obstacles: 3, penalty_value: 2.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
  - {name: paper10-more}  # 20,000 more with 10 obstacles, as in sweeps/agents9-curriculum.yaml
  - {name: paper10-more2}  # and 20,000 more (100,000 in all)
  - {name: paper10-more3}  # a sixth stage, added later: do the two seeds at 47-48% in formation after stage 5 catch up?
env: {n_agents: 9, observed_obstacles: 3}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
