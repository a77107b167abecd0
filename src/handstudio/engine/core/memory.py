"""Handing freed memory back to the system.

glibc's malloc keeps memory that large, short-lived numpy temporaries leave in its heap
(its mmap threshold grows with every large block freed, so later blocks of that size come
from the heap), and a process's resident size stays at that high-water mark. A step that
makes many large temporaries and then holds large results (the level-5 glTF bake: its
topology's sort keys, then the vertex arrays) calls `release_free_memory()` in between.
"""
from __future__ import annotations

import ctypes


def release_free_memory() -> bool:
    """glibc's malloc_trim(0): free heap pages go back to the system. Returns whether it
    ran (False where there is no glibc, e.g. macOS, Windows, musl)."""

    try:
        ctypes.CDLL(None).malloc_trim(0)
    except (OSError, AttributeError, TypeError):
        return False
    return True
