# A curriculum over the number of obstacles: the agents observe only the 3 nearest obstacles
# (observed_obstacles: 3), so their observation has the same size with 3 obstacles and with
# the paper's 10. 20,000 episodes with 3 obstacles at penalties of -1, then 20,000 with 3 at
# the paper's -10, then 20,000 with the paper's 10 obstacles at -10, and twice 20,000 more with 10;
# each stage starts from the previous stage's learner. MATD3 and MADDPG, seeds 1-4. With 3
# obstacles, observing the 3 nearest is observing all of them, so MATD3's first two stages are
# the 3-obstacle curriculum of docs/results.md.
# About 2.5 hours here, two trials at a time (stages 1-4 ran in 115 minutes on 2026-12-15, stage 5 in 26;
# adding seeds or a stage to a finished sweep folder runs only the new trials).
#   flockrl sweep sweeps/curriculum-obstacles.yaml --out sweeps/curriculum-obstacles --max-concurrent 2
name: curriculum-obstacles
algos: [matd3, maddpg]
seeds: [1, 2, 3, 4]
stages:
  - {name: soft3, n_obstacles: 3, penalty_value: 1.0}
  - {name: paper3, n_obstacles: 3}
  - {name: paper10}
  - {name: paper10-more}  # 20,000 more episodes as stage 3: does longer training with 10 help?
  - {name: paper10-more2}  # and 20,000 more again
train: {episodes: 20000, num_envs: 100, tensorboard: false}
env: {observed_obstacles: 3}
evaluate: {episodes: 1000}
