# Do the update's bf16 matmuls (oneDNN's bf16 products on CPUs that have them, autocast
# elsewhere; docs/design.md) change learning? MATD3 at the paper's
# hyper-parameters, 10,000 episodes, fp32 against bf16, three seeds each (seeds 1-3: seed 0
# is the 300k reproduction's).
#   flockrl sweep sweeps/precision.yaml --out sweeps/precision --max-concurrent 1
name: precision
preset: paper-matd3
algos: [matd3]
seeds: [1, 2, 3]
variants:
  - {}
  - {precision: bf16}
train: {episodes: 10000, num_envs: 16, tensorboard: false}  # 16 worlds, as published
evaluate: {episodes: 1000}
