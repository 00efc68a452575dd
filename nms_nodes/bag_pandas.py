"""A pandas loader for nms bags: the export columns of a run as a DataFrame.

pandas is optional (it comes with statsmodels here): it is imported when the loader is
called, and its absence is a one-line :class:`~nms_nodes.errors.BagError`.
"""

from __future__ import annotations

from pathlib import Path

from nms_nodes.errors import BagError

__all__ = ['to_dataframe']


def to_dataframe(path):
    """The signals of the bag at ``path`` as ``nms bag export`` writes them, as a DataFrame.

    One row per servo tick 0..N-1, one float64 column per export column of the run
    (``nms_msgs_py.EXPORT_COLUMNS`` for roll tracking, ``HW_EXPORT_COLUMNS`` for a
    stick-perturbation run), in their order, SI units; the first column is ``t`` (s).
    ``df.attrs['units']`` is {column: unit}; ``df.attrs['bag']`` the bag's path.

    Raises
    ------
    BagError
        pandas is not installed, or the bag cannot be read (as ``nms bag export``).
    """
    try:
        import pandas as pd
    except ImportError:
        raise BagError('to_dataframe needs pandas, which is not installed (pip install '
                       'pandas; or use nms bag export to .npz/.csv)')
    from nms_nodes.bag import column_units, export_table
    path = Path(path)
    _, spec, sig = export_table(path)
    names = [c for c, _, _ in spec]
    df = pd.DataFrame({c: sig[c] for c in names}, columns=names)
    df.attrs['units'] = column_units(spec)
    df.attrs['bag'] = str(path)
    return df
