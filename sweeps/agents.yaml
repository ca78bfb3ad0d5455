# More agents: MATD3 at the paper's hyper-parameters without obstacles (where five agents reach
# their diamond at the goal in 20,000 episodes, docs/results.md), with 5, 9 and 17 agents, each
# with its own networks and with one shared actor and twin critic fed a one-hot agent id
# (--share-params). Seeds 1-2. The unshared critics' input grows with N^2 (every agent's
# observation of every other), so the 17-agent trials are the slow ones.
#   flockrl sweep sweeps/agents.yaml --out sweeps/agents --max-concurrent 1
name: agents
preset: paper-matd3
algos: [matd3]
seeds: [1, 2]
grid: {n_agents: [5, 9, 17]}
variants:
  - {}
  - {share_params: true}
env: {n_obstacles: 0}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
