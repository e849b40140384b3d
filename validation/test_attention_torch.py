"""ops.attention against upstream's CrossAttention rebuilt from torch modules in float64:
PositionalEmbedding(8) (torch.ger, sin/cos), Q/K/V nn.Linear(264 -> 256, bias=False),
nn.MultiheadAttention(256, 4) seq-first, and the concatenation with the current feature.

Tolerance model: a float64 chain of Linear layers (sums of 264 terms), the softmax (exp, a sum, a
division), sin / cos positional terms and the out-projection; the softmax's and transcendentals'
rounding is not modelled term by term here, so a stated tolerance rtol 1e-10 (~ 4.5e5 u) + atol 1e-12
applies, as before; the report shows its measured headroom.
"""

import numpy as np
import pytest

from cmfiou_ref.ops.attention import cross_attention, cross_attention_backward, default_inv_freq
from validation._refs import require

RTOL, ATOL = 1e-10, 1e-12
REFERENCE = "torch"
MODEL = "float64 chain with softmax exp and sin/cos, not modelled term by term"


def _upstream(torch, E, heads):
    class PositionalEmbedding(torch.nn.Module):
        def __init__(self, demb):
            super().__init__()
            self.register_buffer("inv_freq", 1 / (10000 ** (torch.arange(0.0, demb, 2.0) / demb)))

        def forward(self, pos_seq, batch_size):
            s = torch.ger(pos_seq, self.inv_freq)
            return torch.cat([s.sin(), s.cos()], dim=-1)[:, None, :].expand(-1, batch_size, -1)

    class CrossAttention(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.pos_en = PositionalEmbedding(8)
            self.Q_linear = torch.nn.Linear(E + 8, E, bias=False)
            self.K_linear = torch.nn.Linear(E + 8, E, bias=False)
            self.V_linear = torch.nn.Linear(E + 8, E, bias=False)
            self.att = torch.nn.MultiheadAttention(E, heads)

        def forward(self, inputs, Q_in):  # N, B, C
            batch_size, seq_len = inputs.shape[1], inputs.shape[0]
            pos_input = self.pos_en(torch.arange(seq_len, dtype=inputs.dtype) + 1, batch_size)
            inputs_pos = torch.cat([inputs, pos_input], -1)
            pos_q = self.pos_en(torch.tensor([float(seq_len)], dtype=inputs.dtype), batch_size)
            q_in_pos = torch.cat([Q_in, pos_q], -1)
            return self.att(self.Q_linear(q_in_pos), self.K_linear(inputs_pos), self.V_linear(inputs_pos))[0]

    return CrossAttention().double()


@pytest.mark.parametrize("L", [1, 2, 3])
def test_cross_attention_matches_torch(L, xcheck):
    torch = require("torch", "pip install torch==2.13.0 (the CPU wheel)")
    torch.manual_seed(0)  # only for the reference module's own init; our side takes its tensors
    rng = np.random.default_rng(L)
    E, R = 256, 12
    m = _upstream(torch, E, 4)
    with torch.no_grad():
        m.att.in_proj_bias.normal_()
        m.att.out_proj.bias.normal_()
    # upstream's buffer is made in float32 (then cast): the float32 rounding of our frequencies
    xcheck.exact("inv_freq", default_inv_freq(dtype=np.float32).astype(np.float64), m.pos_en.inv_freq.numpy(),
                 "exact: the float32 rounding of the same frequencies")
    x = rng.standard_normal((L, R, E))
    xt = torch.tensor(x, requires_grad=True)
    cur = xt[L - 1:L]  # the current stage, the same tensor as the last key (upstream)
    ot = torch.cat([m(xt, cur), cur], -1)[0]  # (R, 2E)
    names = ["Q_linear.weight", "K_linear.weight", "V_linear.weight", "att.in_proj_weight", "att.in_proj_bias",
             "att.out_proj.weight", "att.out_proj.bias"]
    params = dict(m.named_parameters())
    ws = [params[n].detach().numpy() for n in names]
    out, cache = cross_attention(x, None, *ws, m.pos_en.inv_freq.numpy(), num_heads=4)
    xcheck.tolerance("out", out, ot.detach().numpy(), RTOL, ATOL, MODEL)
    dout = rng.standard_normal(out.shape)
    (ot * torch.tensor(dout)).sum().backward()
    g = cross_attention_backward(dout, cache)
    xcheck.tolerance("dinputs", g.inputs, xt.grad.numpy(), RTOL, ATOL, MODEL)
    for ours, n in zip(g[2:], names):
        xcheck.tolerance(f"d{n}", ours, params[n].grad.numpy(), RTOL, ATOL, MODEL)
