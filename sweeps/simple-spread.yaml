# The standard check: MATD3 and MADDPG on PettingZoo's MPE simple_spread (3 agents, continuous
# actions, 25 steps), at openai/maddpg's settings (flockrl's defaults: lr 1e-2, gamma 0.95, batch
# 1024, 64 units, an update per 100 transitions) and its 60,000 episodes, 3 seeds; needs mpe2
# ([bench]). About 12 minutes per run on one thread here (docs/results.md).
#   flockrl sweep sweeps/simple-spread.yaml --out sweeps/simple-spread
name: simple-spread
algos: [matd3, maddpg]
seeds: [0, 1, 2]
train: {env: "mpe2:simple_spread_v4", env_kwargs: {continuous_actions: true}, episodes: 60000,
        num_envs: 8, val_every: 5000, val_episodes: 200, checkpoint_every: 10000}
evaluate: {episodes: 1000}
