# Shared networks, and what closes their gap to own networks: MATD3 at the paper's
# hyper-parameters without obstacles, 5 agents, 20,000 episodes (the cell of sweeps/agents.yaml
# where own networks reach their diamond and shared ones stay 0.6-0.9 km away), with one
# shared actor and twin critic (--share-params) as they are, with each agent's shared critic
# reading its own observation and action first (--own-first), with 128 hidden units instead
# of the paper's 64, and with both; and, for reference, each agent with its own networks
# (share_params: false). Seeds 1-2. docs/results.md, "Shared networks: what the critic reads,
# and its width".
#   flockrl sweep sweeps/shared-critic.yaml --out sweeps/shared-critic --max-concurrent 2
name: shared-critic
preset: paper-matd3
algos: [matd3]
seeds: [1, 2]
variants:
  - {}
  - {own_first: true}
  - {num_units: 128}
  - {own_first: true, num_units: 128}
  - {share_params: false}
env: {n_agents: 5, n_obstacles: 0}
train: {episodes: 20000, num_envs: 100, share_params: true, tensorboard: false}
evaluate: {episodes: 1000}
