import torch

# Tests run beside other work on 2 cores; the per-step networks are tiny, and more than one
# intra-op thread only adds contention (measured ~30x slower on a loaded machine).
torch.set_num_threads(1)
