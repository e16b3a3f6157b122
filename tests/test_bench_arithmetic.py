"""benchmarks/bench_arithmetic.py's FLOP count against an independent reference: an LSTM unrolled by hand."""
import importlib.util
import sys

import torch
from torch.utils.flop_counter import FlopCounterMode

from stages import ROOT

sys.path.insert(0, str(ROOT / "benchmarks"))  # as when it runs as a script: it imports bench_channels_last.py
spec = importlib.util.spec_from_file_location("bench_arithmetic", ROOT / "benchmarks" / "bench_arithmetic.py")
bench_arithmetic = importlib.util.module_from_spec(spec)
spec.loader.exec_module(bench_arithmetic)


def unrolled(lstm: torch.nn.LSTM, x: torch.Tensor) -> torch.Tensor:
    """The same LSTM time step by time step in plain matrix multiplies (batch first, one direction)."""
    for layer in range(lstm.num_layers):
        w_ih, w_hh = getattr(lstm, f"weight_ih_l{layer}"), getattr(lstm, f"weight_hh_l{layer}")
        bias = getattr(lstm, f"bias_ih_l{layer}") + getattr(lstm, f"bias_hh_l{layer}")
        h = c = x.new_zeros(x.shape[0], lstm.hidden_size)
        outputs = []
        for t in range(x.shape[1]):
            i, f, g, o = (torch.mm(x[:, t], w_ih.t()) + torch.mm(h, w_hh.t()) + bias).chunk(4, dim=1)
            c = torch.sigmoid(f) * c + torch.sigmoid(i) * torch.tanh(g)
            h = torch.sigmoid(o) * torch.tanh(c)
            outputs.append(h)
        x = torch.stack(outputs, 1)
    return x


@torch.no_grad()
def test_an_lstms_flops_are_its_unrolled_matmuls():
    torch.manual_seed(0)
    lstm, x = torch.nn.LSTM(7, 5, num_layers=2, batch_first=True), torch.randn(3, 4, 7)
    assert torch.allclose(unrolled(lstm, x), lstm(x)[0], atol=1e-6)  # the reference is the same computation
    with FlopCounterMode(display=False) as counter:
        unrolled(lstm, x)
    assert bench_arithmetic.flops_of(lambda: lstm(x), lstm) == counter.get_total_flops() > 0
