"""cmfiou-ref: the CPU-first NumPy/Numba reference implementation of CMF-IoU.

Layering (imports point downwards only): conventions/_jit <- ops <- nn <- models <- train/golden/cli.
Nothing here imports torch, spconv, shapely or validation/.
"""

__version__ = "0.1.0"
