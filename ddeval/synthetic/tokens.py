"""The synthetic dataset's record tokens: deterministic 32-hex-digit strings, like nuScenes' own."""
from __future__ import annotations

import hashlib


def token(*key) -> str:
    """The token of ``key`` (any repr-able values): the MD5 of its repr, so the same key always gives the same token."""
    return hashlib.md5(repr(key).encode()).hexdigest()
