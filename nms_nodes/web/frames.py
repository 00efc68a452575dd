"""The display page's frame reports and their summary (pure numpy).

The page reports one row per animation frame while a run is running (see
``docs/displays.md``); the columns are :data:`FRAME_FIELDS`, times in Unix seconds on the
server's clock, durations in seconds:

- ``index``: frame number since the run started (0, 1, ...);
- ``t_present``: estimated presentation, the vsync after the frame's callback (``t_draw + T``);
- ``t_draw``: the callback's ``requestAnimationFrame`` timestamp;
- ``interval_s``: time since the previous frame's callback;
- ``dropped``: vsyncs missed in that interval, ``max(0, round(interval / T) - 1)``;
- ``period_s``: the frame period T used;
- ``tick``, ``stamp``: the newest sample drawn (-1 and NaN before the first);
- ``latency_s``: ``t_present - stamp`` of the newest sample drawn;
- ``latency_oldest_s``: the same for the oldest sample new in this frame;
- ``n_new``: samples received since the previous frame (all on screen from this frame on);
- ``n_late``: of those, the ones with latency > 2 T.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nms_nodes.errors import RecordsError

__all__ = ['BAG_FIELDS', 'FRAME_FIELDS', 'TARGET_DROPPED_FRACTION', 'TARGET_ON_TIME_FRACTION',
           'as_array', 'from_records', 'summarise', 'to_records']

FRAME_FIELDS = ('index', 't_present', 't_draw', 'interval_s', 'dropped', 'period_s', 'tick',
                'stamp', 'latency_s', 'latency_oldest_s', 'n_new', 'n_late')

# the target: 95 % of samples on screen within two frame periods of their stamp, < 1 % of
# frames dropped
TARGET_ON_TIME_FRACTION = 0.95
TARGET_DROPPED_FRACTION = 0.01

_F = {name: i for i, name in enumerate(FRAME_FIELDS)}

#: Each report column's field in the bag's ``/nms/display/frames`` records
#: (``nms_msgs_py.DISPLAY_FRAMES``, whose ``t`` is ``t_present`` on the run's time axis): the
#: one correspondence, used both ways (the node's records, the manifest's summary).
BAG_FIELDS = {'index': 'tick', 't_present': 't_present', 't_draw': 't_draw',
              'interval_s': 'interval', 'dropped': 'dropped', 'period_s': 'period',
              'tick': 'sample_tick', 'stamp': 'stamp', 'latency_s': 'latency',
              'latency_oldest_s': 'latency_oldest', 'n_new': 'n_new', 'n_late': 'n_late'}


def as_array(rows: Any) -> np.ndarray:
    """Frame rows (a page's ``frames`` list; JSON null -> NaN) as an (N, 12) float array.

    Raises
    ------
    RecordsError
        If the rows are not N x 12 numbers.
    """
    try:
        a = np.array([[np.nan if v is None else v for v in r] for r in rows], dtype=float) \
            if isinstance(rows, (list, tuple)) else np.asarray(rows, dtype=float)
    except (TypeError, ValueError) as exc:
        raise RecordsError(f'display frame reports: not a table of numbers ({exc})') from None
    if a.size == 0:
        return np.empty((0, len(FRAME_FIELDS)))
    if a.ndim != 2 or a.shape[1] != len(FRAME_FIELDS):
        raise RecordsError(f'display frame reports: shape {a.shape}, expected (N, '
                           f'{len(FRAME_FIELDS)}) columns {", ".join(FRAME_FIELDS)}')
    return a


def to_records(rows: Any, first: int, epoch: float) -> np.ndarray:
    """A page's report rows as ``/nms/display/frames`` records, shape (N, DISPLAY_FRAMES.size):
    numbered from ``first`` in the run (the page's own numbering restarts with a page that
    reconnects), ``t`` the presentation after ``epoch`` (Unix time of the run's t = 0)."""
    from nms_msgs_py import DISPLAY_FRAMES
    a = as_array(rows)
    out = np.full((a.shape[0], DISPLAY_FRAMES.size), np.nan)
    L = DISPLAY_FRAMES.index
    for name, i in _F.items():
        out[:, L[BAG_FIELDS[name]]] = a[:, i]
    out[:, L['tick']] = first + np.arange(a.shape[0])
    out[:, L['t']] = a[:, _F['t_present']] - epoch
    return out


def from_records(recs: Any) -> np.ndarray:
    """``/nms/display/frames`` records back as report rows (:data:`FRAME_FIELDS`), the
    frame's number in the run as ``index``."""
    from nms_msgs_py import DISPLAY_FRAMES
    recs = np.asarray(recs, dtype=float).reshape(-1, DISPLAY_FRAMES.size)
    return recs[:, [DISPLAY_FRAMES.index[BAG_FIELDS[name]] for name in FRAME_FIELDS]]


def _stats_ms(x: np.ndarray) -> dict[str, float | None]:
    x = x[np.isfinite(x)]
    if x.size == 0:
        return {'p50': None, 'p95': None, 'max': None}
    p50, p95 = np.percentile(x, [50, 95])
    return {'p50': 1e3 * float(p50), 'p95': 1e3 * float(p95), 'max': 1e3 * float(x.max())}


def summarise(frames: Any) -> dict[str, Any]:
    """Summary of a run's frame reports.

    Parameters
    ----------
    frames : array_like, shape (N, 12)
        Rows of :data:`FRAME_FIELDS`.

    Returns
    -------
    dict
        ``frames`` (N), ``refresh_hz`` (1 / median period), ``dropped`` (vsyncs missed),
        ``dropped_fraction`` (dropped / (frames + dropped)), ``samples`` (sum of n_new),
        ``late`` (sum of n_late), ``on_time_fraction`` (1 - late / samples),
        ``latency_ms`` and ``latency_oldest_ms`` (p50, p95, max over the frames that drew a
        new sample, n_new >= 1), ``meets_target`` (on time >= 95 % and dropped < 1 %).
        Undefined values (no frames, no samples) are None; ``meets_target`` is then False.
    """
    a = as_array(frames)
    n = int(a.shape[0])
    col = {name: a[:, i] for name, i in _F.items()}
    period = col['period_s'][np.isfinite(col['period_s']) & (col['period_s'] > 0)]
    dropped = int(np.nansum(col['dropped']))
    samples = int(np.nansum(col['n_new']))
    late = int(np.nansum(col['n_late']))
    fresh = np.nan_to_num(col['n_new']) >= 1
    dropped_fraction = dropped / (n + dropped) if n + dropped > 0 else None
    on_time = 1.0 - late / samples if samples > 0 else None
    return {
        'frames': n,
        'refresh_hz': float(1.0 / np.median(period)) if period.size else None,
        'dropped': dropped,
        'dropped_fraction': dropped_fraction,
        'samples': samples,
        'late': late,
        'on_time_fraction': on_time,
        'latency_ms': _stats_ms(col['latency_s'][fresh]),
        'latency_oldest_ms': _stats_ms(col['latency_oldest_s'][fresh]),
        'meets_target': bool(n > 0 and on_time is not None and dropped_fraction is not None
                             and on_time >= TARGET_ON_TIME_FRACTION
                             and dropped_fraction < TARGET_DROPPED_FRACTION),
    }
