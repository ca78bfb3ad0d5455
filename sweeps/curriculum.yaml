# A curriculum that gets MATD3 to its formation at the goal through the paper's ten obstacles
# (docs/results.md, "Reaching the formation at the goal"): 20,000 episodes with constant
# penalties of -1 instead of -10 (collisions, lost links and obstacles), then 20,000 from that
# learner with the paper's -10, then 20,000 more. Each stage starts from the previous stage's
# learner of the same seed (init_from); a fresh buffer and fresh counters. The paper's
# hyper-parameters otherwise, seeds 1-2. About 20 minutes here, two trials at a time.
#   flockrl sweep sweeps/curriculum.yaml --out sweeps/curriculum --max-concurrent 2
#   flockrl report sweeps/curriculum --out report/curriculum
name: curriculum
algos: [matd3]
seeds: [1, 2]
stages:
  - {name: soft, penalty_value: 1.0}
  - {name: paper}
  - {name: paper-more}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
