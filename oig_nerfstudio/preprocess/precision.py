"""Precision of the preprocessing models (SAM's image encoder and mask decoder, CLIP's image encoder).

``auto`` means bfloat16 autocast on CUDA and float32 elsewhere; the resolved value (never ``auto``)
is what the feature cache keys, so a cache written on a GPU in bfloat16 is not mistaken for a
float32 one. Outputs are always cast back to float32 by the callers.
"""

from __future__ import annotations

import contextlib
from typing import ContextManager, Literal, Union

import torch

Precision = Literal["auto", "float32", "bfloat16"]

PRECISIONS = ("auto", "float32", "bfloat16")


def resolve_precision(precision: str, device: Union[str, torch.device], what: str = "encoder") -> str:
    """``float32`` or ``bfloat16``: what ``precision`` means on ``device`` (auto: bfloat16 on CUDA, else float32).

    Args:
        precision: auto, float32 or bfloat16.
        device: where the model runs.
        what: the model part, for the error message.
    """
    if precision not in PRECISIONS:
        raise ValueError(f"unknown {what} precision {precision!r}: use auto, float32 or bfloat16")
    if precision == "auto":
        return "bfloat16" if torch.device(device).type == "cuda" else "float32"
    return precision


def autocast(precision: str, device: Union[str, torch.device]) -> ContextManager:
    """bfloat16 autocast on ``device`` for a resolved ``bfloat16``; a no-op context for ``float32``."""
    if precision == "bfloat16":
        return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16)
    if precision != "float32":
        raise ValueError(f"autocast needs a resolved precision (float32 or bfloat16), got {precision!r}")
    return contextlib.nullcontext()


__all__ = ["PRECISIONS", "Precision", "autocast", "resolve_precision"]
