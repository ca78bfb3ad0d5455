# The paper's experiment: both algorithms at Tables I/II, 300,000 episodes, 5 seeds.
#   flockrl sweep sweeps/paper.yaml --out sweeps/paper [--address ray://HOST:10001, with sweeps/paper on storage shared at the same path]
name: paper
algos: [matd3, maddpg]
seeds: [0, 1, 2, 3, 4]
train: {episodes: 300000, num_envs: 100, keep_checkpoints: true, checkpoint_every: 10000}
env: {n_agents: 5, n_obstacles: 10}
evaluate: {episodes: 1000}
