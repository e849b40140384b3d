"""Operators: one module per family, each with forward kernels, hand-written backward kernels and a thin
validating wrapper (`out, cache = op(...)`, `dinputs = op_backward(dout, cache)`), STYLE.md."""
