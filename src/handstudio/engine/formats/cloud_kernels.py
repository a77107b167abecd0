"""Compiled (numba) kernels of the point-cloud readers (their plain-Python references are
tests/engine/reference_numpy.py's `lzf_reference` and `skip_list_element_reference`).

Two loops of engine.data.pointclouds cannot be vectorised, because each step's position
depends on the previous step's data, and were pure Python (a 10 MB PLY with a face element
before its vertices took 42 s; a 2.3 MB LZF block 27-37 s):

* `lzf_kernel`: LZF (liblzf) decompression into a preallocated buffer, as PCD's
  binary_compressed mode stores each field block.
* `skip_list_element`: the byte offset after `count` items of a binary PLY element with
  list properties (each list's length is read from its count field).

Both return negative codes instead of raising (numba), which the callers turn into
HandStudioError naming the file.
"""
from __future__ import annotations

import numpy as np
from numba import njit

# lzf_kernel's status codes
LZF_OK = 0
LZF_LITERAL_PAST_END = -1
LZF_TRUNCATED = -2
LZF_BAD_REFERENCE = -3
LZF_OUTPUT_OVERFLOW = -4


@njit(cache=True, nogil=True)
def lzf_kernel(src, out):
    """Decompress LZF bytes src (uint8) into out (uint8, its length the expected size).

    Returns (status, bytes written): status LZF_OK, or a negative code above.
    """
    ip, op = 0, 0
    n, m = src.shape[0], out.shape[0]
    while ip < n:
        ctrl = src[ip]
        ip += 1
        if ctrl < 32:                              # a literal run of ctrl + 1 bytes
            length = ctrl + 1
            if ip + length > n:
                return LZF_LITERAL_PAST_END, op
            if op + length > m:
                return LZF_OUTPUT_OVERFLOW, op
            for k in range(length):
                out[op + k] = src[ip + k]
            ip += length
            op += length
        else:                                      # a back reference
            length = ctrl >> 5
            if length == 7:
                if ip >= n:
                    return LZF_TRUNCATED, op
                length += src[ip]
                ip += 1
            if ip >= n:
                return LZF_TRUNCATED, op
            ref = op - ((ctrl & 0x1F) << 8) - 1 - src[ip]
            ip += 1
            length += 2
            if ref < 0:
                return LZF_BAD_REFERENCE, op
            if op + length > m:
                return LZF_OUTPUT_OVERFLOW, op
            for k in range(length):                # byte by byte: overlapping copies repeat
                out[op + k] = out[ref + k]
            op += length
    return LZF_OK, op


@njit(cache=True, nogil=True, inline="always")
def _uint_at(data, pos, size, big):
    v = 0
    for k in range(size):
        b = np.int64(data[pos + (k if big else size - 1 - k)])
        v = (v << 8) | b
    return v


@njit(cache=True, nogil=True)
def skip_list_element(data, pos, count, item_sizes, count_sizes, count_signed, big):
    """Byte offset after `count` items of a binary PLY element, starting at `pos`.

    data         : (n,) uint8 the whole file
    item_sizes   : (P,) int64 bytes of each property's value (of each list entry for lists)
    count_sizes  : (P,) int64 bytes of each list property's count field, 0 for scalars
    count_signed : (P,) bool  whether that count field is a signed type
    big          : bool       big-endian
    Returns the offset, or -1 if the data ends inside the element, -2 for a negative length.
    """
    n = data.shape[0]
    P = item_sizes.shape[0]
    for _ in range(count):
        for j in range(P):
            cs = count_sizes[j]
            if cs == 0:
                pos += item_sizes[j]
            else:
                if pos + cs > n:
                    return -1
                k = _uint_at(data, pos, cs, big)
                if count_signed[j] and k >= (np.int64(1) << (8 * cs - 1)):
                    return -2
                pos += cs + k * item_sizes[j]
            if pos > n:
                return -1
    return pos


