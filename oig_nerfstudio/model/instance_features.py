"""The rendered instance feature of a Gaussian: ``(normalize(f) + 1) / 2`` (OpenGaussian's and the reference's), with
its gradient written out.

With ``d = max(||f||, eps)`` (``torch.nn.functional.normalize``'s ``eps = 1e-12``) and ``n = f / d``:

    y = (n + 1) / 2
    dL/df = (g - n (n . g)) / (2 d)   where ||f|| >  eps   (g = dL/dy)
    dL/df = g / (2 eps)               where ||f|| <= eps   (the clamp holds d there: autograd's clamp_min passes
                                                            no gradient at the bound either)

The forward is the same sequence of operations as ``(F.normalize(f, dim=-1) + 1) / 2``, so its values are equal to
the bit; autograd would record a node for each of its steps (norm, clamp, division, shift, halving) and replay them
in the backward, at every step of the instance and codebook stages, where a step waits on the host: the written-out
backward is one node and a few elementwise passes.
:func:`half_normalized_reference` is the plain expression, compared with it in the tests.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

NORMALIZE_EPS = 1e-12
"""``torch.nn.functional.normalize``'s default ``eps``: the smallest norm a feature is divided by."""


def half_normalized_reference(f: Tensor) -> Tensor:
    """``(normalize(f) + 1) / 2`` by autograd (the reference of :func:`half_normalized`). [N, C] -> [N, C]"""
    return (F.normalize(f, dim=-1) + 1.0) / 2.0


class _HalfNormalized(torch.autograd.Function):
    @staticmethod
    def forward(ctx, f: Tensor) -> Tensor:
        d = torch.linalg.vector_norm(f, dim=-1, keepdim=True).clamp_min_(NORMALIZE_EPS)
        y = (f / d).add_(1.0).div_(2.0)
        ctx.save_for_backward(f, d)
        return y

    @staticmethod
    def backward(ctx, g: Tensor) -> Tensor:
        f, d = ctx.saved_tensors
        n = f / d
        # where the clamp holds d at eps (||f|| <= eps, so d == eps) the norm's path carries no gradient
        dot = (n * g).sum(-1, keepdim=True).mul_(d > NORMALIZE_EPS)
        return (g - n * dot).div_(d).mul_(0.5)


def half_normalized(f: Tensor) -> Tensor:
    """``(normalize(f) + 1) / 2`` per row, with the written-out gradient (module docstring). [N, C] -> [N, C]"""
    return _HalfNormalized.apply(f)
