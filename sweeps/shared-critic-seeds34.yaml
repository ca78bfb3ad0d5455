# Two more seeds (3, 4) of the two cells of sweeps/shared-critic.yaml that reach the diamond:
# shared networks with each agent's critic reading its own blocks first and 128 units, and own
# networks. Together with that sweep's seeds 1-2 these are four seeds a cell. docs/results.md,
# "Shared networks: what the critic reads, and its width".
#   flockrl sweep sweeps/shared-critic-seeds34.yaml --out sweeps/shared-critic-seeds34
name: shared-critic-seeds34
preset: paper-matd3
algos: [matd3]
seeds: [3, 4]
variants:
  - {own_first: true, num_units: 128}
  - {share_params: false}
env: {n_agents: 5, n_obstacles: 0}
train: {episodes: 20000, num_envs: 100, share_params: true, tensorboard: false}
evaluate: {episodes: 1000}
