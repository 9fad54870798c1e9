"""Checksums of the arrays jaxdet writes (training checkpoints, exported models), checked when they are read.

A digest is the SHA-256 of an array's dtype, shape and bytes (C order), as 32 hex digits: a flipped bit, a
truncated or swapped array changes it. Orbax's own metadata (tree structure, shapes, dtypes) is checked by the
readers before the arrays are restored; the digest covers the values.
"""
from __future__ import annotations

import hashlib

import numpy as np

__all__ = ["array_digest", "tree_digests", "mismatches"]


def _host(x) -> np.ndarray:
    """A host copy of a NumPy or jax array; for an array spread over several processes (replicated, as the
    train state is), this process's first shard."""
    if hasattr(x, "is_fully_addressable") and not x.is_fully_addressable:
        x = x.addressable_data(0)
    return np.ascontiguousarray(np.asarray(x))


def array_digest(x) -> str:
    """32 hex digits of SHA-256 over ``dtype``, ``shape`` and the bytes of ``x`` (NumPy or jax array)."""
    a = _host(x)
    h = hashlib.sha256(f"{a.dtype.str}{a.shape}".encode())
    h.update(a.reshape(-1).view(np.uint8).data if a.size else b"")
    return h.hexdigest()[:32]


def tree_digests(leaves) -> list[str]:
    """``array_digest`` of each array in ``leaves`` (a list), in order."""
    return [array_digest(x) for x in leaves]


def mismatches(leaves, digests, names) -> list[str]:
    """Names of the arrays whose digest differs from the recorded ``digests`` (all of them if the counts
    differ)."""
    if len(digests) != len(leaves):
        return list(names)
    return [n for n, x, d in zip(names, leaves, digests) if array_digest(x) != d]
