"""Running out of GPU memory in the preprocessing: what the SAM decoder's prompt batches and CLIP's
crop batches share (halve the batch and warn, or give up at one item), and CUDA's message in short.

The callers catch ``torch.cuda.OutOfMemoryError`` and act on it outside their ``except`` block, so
the traceback no longer holds the failed batch's tensors when the cache is emptied here.
"""

from __future__ import annotations

import warnings

import torch


def cuda_said(err: BaseException) -> str:
    """The first line of an out-of-memory error (CUDA's own text runs to several lines)."""
    text = str(err)
    return text.splitlines()[0] if text else "out of memory"


def halve_batch(
    failed: int, what: str, unit: str, option: str, advice: str, reason: str, stacklevel: int = 2
) -> int:
    """The batch size to go on with after ``failed`` items at once ran ``what`` out of GPU memory.

    Half of ``failed``, with a ``RuntimeWarning`` naming ``option`` (shown by default, unlike
    ResourceWarning), once the CUDA cache is emptied; at one item, ``torch.cuda.OutOfMemoryError``
    with ``advice`` instead.

    Args:
        failed: items in the batch that did not fit. what: the model part, e.g. "SAM's mask decoder".
        unit: one item, e.g. "point prompt" (plural: + "s"). option: the setting to lower.
        advice: what to do when one item does not fit. reason: :func:`cuda_said` of the error.
        stacklevel: the warning's frame, counted as ``warnings.warn`` would count it in the function
            that calls this (2: that function's caller; one more for each frame in between, such as
            a private method or a ``@torch.no_grad()`` wrapper), so it points at the user's call of
            the public function.
    """
    if failed <= 1:
        raise torch.cuda.OutOfMemoryError(
            f"{what} ran out of GPU memory on a single {unit}: {advice}. CUDA said: {reason}"
        )
    size = failed // 2
    if torch.cuda.is_available():
        torch.cuda.empty_cache()
    warnings.warn(
        f"{what} ran out of GPU memory on {failed} {unit}s at once; going on with {size} "
        f"(set {option} to at most this to skip the retry)",
        RuntimeWarning,
        stacklevel=stacklevel + 1,
    )
    return size


__all__ = ["cuda_said", "halve_batch"]
