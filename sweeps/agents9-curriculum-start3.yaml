# The nine-agent obstacle curriculum of sweeps/agents9-curriculum.yaml with its first stage at a
# penalty of -3 instead of -1: 20,000 episodes with 3 obstacles at -3, then 20,000 with 3 at the
# paper's -10, then 20,000 with the paper's 10 at -10 (3 nearest obstacles observed). With -1
# the nine agents learn to push through obstacles in stage 1 (6 hits per episode) and never
# unlearn it; with five agents -3 in one stage traded reaching the slots for half the hits
# (sweeps/obstacle-penalty.yaml). Here too: half the hits at stage 3, and no flock at the goal. MATD3 at the
# paper's hyper-parameters, seeds 1-2 (docs/results.md, "A first stage at -3"). About 20
# minutes per trial on one core of the Zen 4 EPYC.
#   flockrl sweep sweeps/agents9-curriculum-start3.yaml --out sweeps/agents9-curriculum-start3 --max-concurrent 2
name: agents9-curriculum-start3
algos: [matd3]
seeds: [1, 2]
stages:
  - {name: mid3, n_obstacles: 3, penalty_value: 3.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
env: {n_agents: 9, observed_obstacles: 3}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
