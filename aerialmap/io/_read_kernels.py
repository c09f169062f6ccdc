"""numba kernels that copy decoded LAS records into the cloud's arrays on every core (numpy's strided
copies of the record fields run on one core, beside a decoder that uses all of them)."""

from __future__ import annotations

import numba as nb


@nb.njit(parallel=True, cache=True, nogil=True)
def scale_into(ints, scale, offset, out):
    """``out = ints * scale + offset`` (the LAS coordinate transform; ``ints`` may be a strided field)."""
    for i in nb.prange(ints.shape[0]):
        out[i] = ints[i] * scale + offset


@nb.njit(parallel=True, cache=True, nogil=True)
def copy_into(src, out):
    """``out[:] = src`` (``src`` may be a strided field; ``out`` a column of a 2-D array)."""
    for i in nb.prange(src.shape[0]):
        out[i] = src[i]


@nb.njit(parallel=True, cache=True, nogil=True)
def bits_into(src, mask, shift, out):
    """``out[:] = (src & mask) >> shift``: a bit field of the records (e.g. the return number) on every
    core (laspy's extraction runs serially with temporaries)."""
    for i in nb.prange(src.shape[0]):
        out[i] = (src[i] & mask) >> shift
