"""The compiled walk over an MCAP chunk's records, for the chunks whose message indexes do not
account for them (no index, a damaged one, a salvaged chunk): each record's length says
where the next begins, a sequential loop no numpy operation can express. In a module of its
own so that numba (0.3 s of import and 0.5 s of set-up, 100 MiB) loads only when one is met."""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def walk_records(buf, start, end):
    """Records of an MCAP chunk's record region buf[start:end].

    Returns (opcode, body offset, body length, channel id, log time) arrays; channel id and log
    time are only meaningful for Message records (opcode 5). Stops at the first record that
    does not fit, and returns its offset as the last value (== end when all records fit).
    """
    n_max = (end - start) // 9 + 1
    ops = np.empty(n_max, np.uint8)
    offs = np.empty(n_max, np.int64)
    lens = np.empty(n_max, np.int64)
    chans = np.empty(n_max, np.int64)
    times = np.empty(n_max, np.int64)
    k = 0
    pos = start
    while pos + 9 <= end:
        op = buf[pos]
        length = np.int64(0)
        for i in range(8):
            length |= np.int64(buf[pos + 1 + i]) << (8 * i)
        if length < 0 or pos + 9 + length > end:
            break
        body = pos + 9
        ch = np.int64(-1)
        lt = np.int64(0)
        if op == 5:
            if length < 22:
                break
            ch = np.int64(buf[body]) | (np.int64(buf[body + 1]) << 8)
            for i in range(8):
                lt |= np.int64(buf[body + 6 + i]) << (8 * i)
        ops[k] = op
        offs[k] = body
        lens[k] = length
        chans[k] = ch
        times[k] = lt
        k += 1
        pos = body + length
    return ops[:k], offs[:k], lens[:k], chans[:k], times[:k], pos
