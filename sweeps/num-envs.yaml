# Does collecting with 100 parallel worlds instead of 16 change learning? One vector step of
# 100 worlds is exactly one update at the paper's 100 transitions per update, so the loop runs
# far fewer small ops per update (see docs/benchmarks.md). MATD3 at the paper's settings,
# 10,000 episodes, seeds 1-3; the 16-world runs of the same seeds are the fp32 trials of
# sweeps/precision.yaml (docs/results/precision-reg/). Result (2026-12-14, docs/results.md):
# mean return -405 against -416, as good within seed noise, 1.4-1.8x faster; the paper presets
# have collected with 100 worlds since.
#   flockrl sweep sweeps/num-envs.yaml --out sweeps/num-envs --max-concurrent 2
name: num-envs
preset: paper-matd3
algos: [matd3]
seeds: [1, 2, 3]
variants:
  - {num_envs: 100}
train: {episodes: 10000, tensorboard: false}
evaluate: {episodes: 1000}
