"""Comparing floats that two code paths compute.

Bit-exactness is asserted only where one computation is repeated the same way on one machine
(determinism, resume == uninterrupted, a batch of B == B runs of one). Where two code paths
(another module instance, another process) compute the same quantity, torch may pick other
kernels for them on another CPU (MKL, oneDNN and ATen dispatch on the instruction set), and
their last bits differ: those comparisons use ``assert_float32_close``. Weights *copied* from one
network into another (``load_state_dict``, a wire message) are no computation: ``same_weights``
compares them bit for bit on any CPU.
"""

import numpy as np
import torch

# float32's epsilon is 1.19e-7: rtol 1.3e-6 leaves ~11 units in the last place, what reordered sums
# through a few layers leave; atol 1e-5 for values near zero (torch.testing's float32 defaults).
FLOAT32_RTOL, FLOAT32_ATOL = 1.3e-6, 1e-5


def assert_float32_close(actual, expected, msg: str | None = None) -> None:
    """``actual`` and ``expected`` (arrays, tensors or floats) agree within float32 rounding, with the
    same shape; a dtype of float64 is compared as float32 results carried in float64."""
    a, e = (torch.as_tensor(np.asarray(x) if not isinstance(x, torch.Tensor) else x) for x in (actual, expected))
    assert a.shape == e.shape, (msg, tuple(a.shape), tuple(e.shape))
    torch.testing.assert_close(a.double(), e.double(), rtol=FLOAT32_RTOL, atol=FLOAT32_ATOL, msg=msg)


def _tensors(weights) -> list[torch.Tensor]:
    return [p.detach() for p in weights.parameters()] if isinstance(weights, torch.nn.Module) else list(weights)


def same_weights(a, b) -> bool:
    """Whether ``a`` and ``b`` (modules, or lists of their parameter tensors) hold the same weights bit for
    bit: for weights copied from one to the other, which no CPU rounds."""
    a, b = _tensors(a), _tensors(b)
    return len(a) == len(b) and all(torch.equal(p, q) for p, q in zip(a, b, strict=True))
