# Is it the learners or the obstacle field? Both algorithms at the paper's hyper-parameters
# with 0, 3 and the paper's 10 obstacles, 20,000 episodes, seeds 1-2 (seed 0 is the 300k
# reproduction's). Without obstacles the scripted controller succeeds every time; with ten it
# hits one in 39% of episodes, and neither learner reached the formation at the goal in the
# paper's 300k episodes (docs/results.md). About 45 minutes here, two trials at a time.
#   flockrl sweep sweeps/obstacles.yaml --out sweeps/obstacles --max-concurrent 2
name: obstacles
algos: [matd3, maddpg]
seeds: [1, 2]
grid: {n_obstacles: [0, 3, 10]}
train: {episodes: 20000, num_envs: 100, tensorboard: false}
evaluate: {episodes: 1000}
