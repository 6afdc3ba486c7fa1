"""Machine-independent seeds derived from names, so every machine draws the same supports and rollouts.

Python's ``hash()`` is salted per process and NumPy's global state is shared, so fsbench derives each
seed from a SHA-256 of its parts (suite, variant key, purpose, indices) instead.
"""

from __future__ import annotations

import hashlib

import numpy as np


def derive_seed(*parts: object) -> int:
    """A 31-bit seed from the ``/``-joined string form of ``parts`` (stable across machines and runs)."""
    text = "/".join(str(p) for p in parts)
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:4], "little") & 0x7FFFFFFF


def rng(*parts: object) -> np.random.Generator:
    """A NumPy ``Generator`` (PCG64, machine independent) seeded by :func:`derive_seed`."""
    return np.random.default_rng(derive_seed(*parts))
