"""The compiled object walk of the BLF reader, for streams that are not of one fixed stride.

Kept apart so that numba is imported only when a file mixes object types or sizes; the
common case (every object a 48-byte CAN_MESSAGE, as python-can and the DIO write them) is
read with a numpy view alone.
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def walk_objects(buf):  # pragma: no cover - compiled
    """Offsets, types, header sizes and object sizes of the LOBJ stream in ``buf``.

    Returns also the number of bytes skipped while resynchronising after garbage and the
    number of trailing bytes that hold an incomplete object.
    """
    n = buf.shape[0]
    cap = n // 32 + 16
    offs = np.empty(cap, np.int64)
    types = np.empty(cap, np.int32)
    hsize = np.empty(cap, np.int32)
    osize = np.empty(cap, np.int64)
    count = 0
    skipped = 0
    pos = 0
    tail = 0
    while pos + 16 <= n:
        found = -1
        limit = min(pos + 8, n - 3)
        for k in range(pos, limit):
            if buf[k] == 76 and buf[k + 1] == 79 and buf[k + 2] == 66 and buf[k + 3] == 74:
                found = k
                break
        if found < 0:
            # Lost sync: scan for the next signature, counting what is passed over.
            k = pos + 8
            while k + 4 <= n:
                if buf[k] == 76 and buf[k + 1] == 79 and buf[k + 2] == 66 and buf[k + 3] == 74:
                    break
                k += 1
            if k + 4 > n:
                skipped += n - pos
                pos = n
                break
            skipped += k - pos
            pos = k
            continue
        pos = found
        if pos + 16 > n:
            tail = n - pos
            break
        h = buf[pos + 4] | (buf[pos + 5] << 8)
        size = (buf[pos + 8] | (buf[pos + 9] << 8) | (buf[pos + 10] << 16)
                | (np.int64(buf[pos + 11]) << 24))
        otype = buf[pos + 12] | (buf[pos + 13] << 8)
        if size < 16 or h < 16 or h > size:
            # Not a real object header: step past the signature and resync.
            skipped += 4
            pos += 4
            continue
        if pos + size > n:
            tail = n - pos
            break
        if count == cap:
            cap2 = cap * 2
            offs2 = np.empty(cap2, np.int64)
            types2 = np.empty(cap2, np.int32)
            hsize2 = np.empty(cap2, np.int32)
            osize2 = np.empty(cap2, np.int64)
            offs2[:count] = offs[:count]
            types2[:count] = types[:count]
            hsize2[:count] = hsize[:count]
            osize2[:count] = osize[:count]
            offs, types, hsize, osize, cap = offs2, types2, hsize2, osize2, cap2
        offs[count] = pos
        types[count] = otype
        hsize[count] = h
        osize[count] = size
        count += 1
        pos += size
    return offs[:count], types[:count], hsize[:count], osize[:count], skipped, tail
