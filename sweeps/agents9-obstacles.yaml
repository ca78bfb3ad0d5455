# Nine agents with their own networks and the paper's ten obstacles, trained in one stage:
# MATD3 at the paper's hyper-parameters, 40,000 episodes, seeds 1-2 (docs/results.md, "Nine
# agents with ten obstacles"). Without obstacles nine agents settle in their diamond after
# 40,000-50,000 episodes (sweeps/agents9-long.yaml); five agents with ten obstacles stop short
# of the goal in one stage. About 35 minutes for both trials side by side on the Zen 4 EPYC, 62
# on the Zen 2 (2026-12-22, docs/results/agents9-obstacles-fixed).
#   flockrl sweep sweeps/agents9-obstacles.yaml --out sweeps/agents9-obstacles --max-concurrent 2
name: agents9-obstacles
preset: paper-matd3
algos: [matd3]
seeds: [1, 2]
env: {n_agents: 9, n_obstacles: 10}
train: {episodes: 40000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
