"""Copying and repeating what a backbone keeps between flow steps (KV caches, masks, states)."""

from __future__ import annotations

from typing import Any

from torch import Tensor


def copy_cache(cache):
    """A new `DynamicCache` holding copies of `cache`'s tensors: whatever a forward pass appends to or crops
    from the copy (SmolVLA crops in place after each step) never reaches the original."""
    from transformers.cache_utils import DynamicCache

    return DynamicCache(tuple(cache))


def repeat_rows(value: Any, n: int) -> Any:
    """Each row repeated n times (row i → rows i·n … i·n+n−1), for tensors, KV caches and tuples of them."""
    from transformers.cache_utils import DynamicCache

    if isinstance(value, Tensor):
        return value.repeat_interleave(n, 0)
    if isinstance(value, DynamicCache):
        return DynamicCache(tuple((k.repeat_interleave(n, 0), v.repeat_interleave(n, 0), sw) for k, v, sw in value))
    if isinstance(value, tuple):
        return tuple(repeat_rows(item, n) for item in value)
    raise TypeError(f"repeat_rows: cannot repeat a {type(value).__name__}.")
