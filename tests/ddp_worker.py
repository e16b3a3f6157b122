"""Run by tests/test_reproduce.py under torchrun (two gloo processes): one optimizer step of a small
model wrapped by common.distributed, each rank on its own batch; writes this rank's weights after
the step to <out>/rank<R>.pt, so the test can check they equal one process's step on the mean gradient."""
import sys
from pathlib import Path

import torch

from common.distributed import finish, init, unwrap, wrap

out = Path(sys.argv[1])
dist = init("cpu")
torch.manual_seed(0)  # the same initial weights in every process
model = wrap(torch.nn.Sequential(torch.nn.Linear(4, 8), torch.nn.Tanh(), torch.nn.Linear(8, 2)), dist)
optimizer = torch.optim.SGD(model.parameters(), lr=0.5)
generator = torch.Generator().manual_seed(100 + dist.rank)  # each rank its own batch
x, y = torch.randn(6, 4, generator=generator), torch.randn(6, 2, generator=generator)
loss = torch.nn.functional.mse_loss(model(x), y)
optimizer.zero_grad()
loss.backward()
optimizer.step()
torch.save({k: v.detach().clone() for k, v in unwrap(model).state_dict().items()}, out / f"rank{dist.rank}.pt")
finish(dist)
