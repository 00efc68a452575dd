"""Converters between record arrays and ``Float64MultiArray.data``."""

from __future__ import annotations

import array

import numpy as np

from nms_msgs_py.contract import Layout
from nms_nodes.errors import RecordsError

__all__ = ['from_data', 'records_to_arrays', 'signals_from_records', 'to_data']


def to_data(record: np.ndarray) -> array.array:
    """Record (float64, shape (layout.size,)) -> ``array('d')``, which rclpy takes as is."""
    out = array.array('d')
    out.frombytes(np.ascontiguousarray(record, dtype=np.float64).tobytes())
    return out


def from_data(layout: Layout, data) -> np.ndarray:
    """``msg.data`` (array('d') or sequence) -> float64 record; checks the size."""
    rec = np.frombuffer(data, dtype=np.float64) if isinstance(data, array.array) \
        else np.asarray(data, dtype=np.float64)
    if rec.shape != (layout.size,):
        raise ValueError(f'{layout.label}: expected {layout.size} values, got {rec.size}')
    return rec


def records_to_arrays(layout: Layout, rows: np.ndarray) -> dict[str, np.ndarray]:
    """Stack of records (n, layout.size) -> {field name: (n,) array}."""
    rows = np.asarray(rows, dtype=np.float64).reshape(-1, layout.size)
    return {name: rows[:, i] for i, name in enumerate(layout.names)}


def signals_from_records(recs: dict, columns=None) -> dict[str, np.ndarray]:
    """{topic: (n, size) records sorted by tick} -> the export columns (or the ``columns``
    given), one row per tick.

    Rows are ticks 0..N-1 where N is the shortest topic; a missing topic or a tick gap is an
    error (never silently misaligned data).
    """
    from nms_msgs_py.contract import export_columns, topic_by_name
    wanted = [c for c in export_columns(recs) if columns is None or c[0] in columns]
    topics = {tp for _, tp, _ in wanted}
    missing = sorted(topics - set(recs))
    if missing:
        raise RecordsError(f'topic {missing[0]} missing')
    n = min(len(recs[tp]) for tp in topics)
    cols = {}
    for col, topic, fld in wanted:
        layout = topic_by_name(topic).layout
        assert layout is not None  # export columns are data topics
        rows = np.asarray(recs[topic][:n])
        if not np.array_equal(rows[:, 0], np.arange(n)):
            raise RecordsError(f'{topic}: ticks not contiguous')
        cols[col] = rows[:, layout.index[fld]]
    return cols
