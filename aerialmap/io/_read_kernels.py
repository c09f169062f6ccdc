"""numba kernel that copies decoded LAS records into the cloud's arrays on every core (numpy's strided
copies of the record fields run on one core, beside a decoder that uses all of them, and read the chunk
once per field)."""

from __future__ import annotations

import numba as nb


@nb.njit(parallel=True, cache=True, nogil=True)
def fill_records(xi, yi, zi, scales, offsets, x, y, z, inten, inten_out, red, green, blue, rgb_out,
                 b1, m1, s1, o1, b2, m2, s2, o2, b3, m3, s3, o3):
    """Every field the cloud keeps, from one chunk of decoded records, in one pass over the records (each
    record is read once; separate copies read the whole chunk once per field).

    ``x = xi * scales[0] + offsets[0]`` (likewise y, z: the LAS coordinate transform), intensity and the
    colour columns copied, and up to three byte fields ``o = (b & m) >> s`` (return numbers; classes,
    packed before format 6). An empty output array skips its field. Inputs may be strided record fields.
    """
    n = xi.shape[0]
    do_i = inten_out.shape[0] > 0
    do_rgb = rgb_out.shape[0] > 0
    do1 = o1.shape[0] > 0
    do2 = o2.shape[0] > 0
    do3 = o3.shape[0] > 0
    sx, sy, sz = scales[0], scales[1], scales[2]
    ox, oy, oz = offsets[0], offsets[1], offsets[2]
    for i in nb.prange(n):
        x[i] = xi[i] * sx + ox
        y[i] = yi[i] * sy + oy
        z[i] = zi[i] * sz + oz
        if do_i:
            inten_out[i] = inten[i]
        if do_rgb:
            rgb_out[i, 0] = red[i]
            rgb_out[i, 1] = green[i]
            rgb_out[i, 2] = blue[i]
        if do1:
            o1[i] = (b1[i] & m1) >> s1
        if do2:
            o2[i] = (b2[i] & m2) >> s2
        if do3:
            o3[i] = (b3[i] & m3) >> s3
