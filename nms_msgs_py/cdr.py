"""Fast CDR (de)serialisation of ``std_msgs/msg/Float64MultiArray`` records.

The recorder and the bag reader need (tick, t) or the whole record of hundreds of thousands
of messages; parsing the few header fields here avoids a full deserialisation per message.
The nodes publish and take raw CDR too: building and converting a Python message costs
about 20 us per message at each end, a fifth of a lock-step tick's budget per node.
"""

from __future__ import annotations

import struct

import numpy as np

from nms_nodes.errors import CdrError

__all__ = ['CdrError', 'multiarray_data', 'multiarray_header', 'MultiArrayEncoder', 'records']


def _align(pos: int, n: int) -> int:
    # CDR alignment is relative to the start of the payload, after the 4-byte header.
    return pos + (-(pos - 4)) % n


def multiarray_header(raw: bytes) -> tuple[str, int, int]:
    """(label of dim[0] or '', number of doubles, byte offset of the first) of a serialised
    message; the doubles are ``raw[offset:offset + 8 count]``."""
    if len(raw) < 12 or raw[0] != 0x00 or raw[1] != 0x01:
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
                label = bytes(raw[pos:pos + max(slen - 1, 0)]).decode('utf-8')
            pos = _align(pos + slen, 4) + 8  # size, stride
        pos += 4  # data_offset
        (count,) = struct.unpack_from('<I', raw, pos)
        pos = _align(pos + 4, 8)
        if pos + 8 * count > len(raw):
            raise CdrError('truncated data')
        if len(raw) - (pos + 8 * count) > 3:  # CDR pads to 4 at most
            raise CdrError(f'{len(raw) - pos - 8 * count} bytes after the data')
        return label, count, pos
    except (struct.error, UnicodeDecodeError) as exc:
        raise CdrError(str(exc))


def multiarray_data(raw: bytes) -> tuple[str, np.ndarray]:
    """(label of dim[0] or '', data as float64 array view) of a serialised message."""
    label, count, pos = multiarray_header(raw)
    return label, np.frombuffer(raw, dtype='<f8', count=count, offset=pos)


class MultiArrayEncoder:
    """Serialises records of one layout to little-endian CDR ``Float64MultiArray``.

    One record (shape ``(size,)``) gives one dimension ``(label, size, size)``; a block of
    ``n`` consecutive records (shape ``(n, size)``) gives two, ``(label, n, n size)`` and
    ``('field', size, size)``, row-major as ROS defines it. The bytes are what
    ``rclpy.serialization`` writes, except that padding is zeroed (so bags are reproducible).
    """

    def __init__(self, label: str, size: int):
        self.label = label.encode('utf-8') + b'\0'
        self.size = size
        self._heads: dict[int, bytes] = {}

    def _head(self, n: int) -> bytes:
        dims = [(self.label, self.size, self.size)] if n == 0 else \
            [(self.label, n, n * self.size), (b'field\0', self.size, self.size)]
        head = bytearray(b'\x00\x01\x00\x00') + struct.pack('<I', len(dims))
        for lab, size, stride in dims:
            head += struct.pack('<I', len(lab)) + lab
            head += b'\0' * (_align(len(head), 4) - len(head))
            head += struct.pack('<II', size, stride)
        head += struct.pack('<II', 0, max(n, 1) * self.size)  # data_offset, count
        head += b'\0' * (_align(len(head), 8) - len(head))
        return bytes(head)

    def __call__(self, records: np.ndarray) -> bytes:
        """One record ``(size,)`` or a block ``(n, size)`` (float64) -> serialised message."""
        data = np.ascontiguousarray(records, dtype='<f8')
        if data.ndim not in (1, 2) or data.shape[-1] != self.size:
            raise ValueError(f'expected records of {self.size} values, got shape {data.shape}')
        n = 0 if data.ndim == 1 else data.shape[0]
        head = self._heads.get(n)
        if head is None:
            head = self._heads[n] = self._head(n)
        return head + data.tobytes()


def records(raw: bytes, label: str, size: int) -> np.ndarray:
    """The records ``(n, size)`` (a read-only view) of a message that must carry ``label``."""
    got, data = multiarray_data(raw)
    if got != label or data.size == 0 or data.size % size:
        raise CdrError(f'expected {label} records of {size} values, got {got!r} with '
                       f'{data.size} values')
    return data.reshape(-1, size)
