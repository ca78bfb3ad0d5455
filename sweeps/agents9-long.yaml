# Nine agents with their own networks, without obstacles, three times the budget of
# sweeps/agents.yaml: 60,000 episodes with a checkpoint kept every 10,000, seeds 1-2
# (docs/results.md, "Nine agents, 60,000 episodes"). About 70 minutes per trial here, two
# side by side. Then: python benchmarks/checkpoint_curve.py sweeps/agents9-long/trials/* --out ...
#   flockrl sweep sweeps/agents9-long.yaml --out sweeps/agents9-long --max-concurrent 2
name: agents9-long
preset: paper-matd3
algos: [matd3]
seeds: [1, 2]
env: {n_agents: 9, n_obstacles: 0}
train: {episodes: 60000, num_envs: 100, tensorboard: false, keep_checkpoints: true, checkpoint_every: 10000}
evaluate: {episodes: 1000}
