"""Fast access to the ``data`` of a CDR-serialised ``std_msgs/msg/Float64MultiArray``.

The recorder and the bag reader need (tick, t) or the whole record of hundreds of thousands
of messages; parsing the few header fields here avoids a full deserialisation per message.
"""

from __future__ import annotations

import struct

import numpy as np


class CdrError(ValueError):
    """Bytes that are not a little-endian CDR Float64MultiArray."""


def _align(pos: int, n: int) -> int:
    # CDR alignment is relative to the start of the payload, after the 4-byte header.
    return pos + (-(pos - 4)) % n


def multiarray_data(raw: bytes) -> tuple[str, np.ndarray]:
    """(label of dim[0] or '', data as float64 array view) of a serialised message."""
    if len(raw) < 12 or raw[1] != 0x01:
        raise CdrError('not little-endian CDR')
    try:
        pos = 4
        (ndim,) = struct.unpack_from('<I', raw, pos)
        pos += 4
        label = ''
        for i in range(ndim):
            (slen,) = struct.unpack_from('<I', raw, pos)
            pos += 4
            if i == 0:
                label = raw[pos:pos + max(slen - 1, 0)].decode('utf-8')
            pos = _align(pos + slen, 4) + 8  # size, stride
        pos += 4  # data_offset
        (count,) = struct.unpack_from('<I', raw, pos)
        pos = _align(pos + 4, 8)
        if pos + 8 * count > len(raw):
            raise CdrError('truncated data')
        return label, np.frombuffer(raw, dtype='<f8', count=count, offset=pos)
    except (struct.error, UnicodeDecodeError) as exc:
        raise CdrError(str(exc))
