import torch

# The suite runs many tiny tensor ops; on a 2-core machine intra-op threads only add
# contention (measured ~10x slower for tiny training runs), so tests use one thread.
torch.set_num_threads(1)
