"""nms_nodes.bag_pandas.to_dataframe: a run's export columns as a pandas DataFrame."""

import sys

import numpy as np
from numpy.testing import assert_array_equal
import pytest

import helpers_bags as H
import helpers_hw_bags as HW
from nms_msgs_py import EXPORT_COLUMNS, export_columns
from nms_nodes import bag as B
from nms_nodes.bag_pandas import to_dataframe
from nms_nodes.errors import BagError

pd = pytest.importorskip('pandas')


def assert_frame_is_export(df, bag, tmp_path, spec):
    """The frame holds exactly what nms bag export writes to .npz: the columns in order,
    one row per tick, the same doubles, the same units."""
    npz = np.load(B.export(bag, tmp_path / 'x.npz'))
    names = [c for c, _, _ in spec]
    assert list(df.columns) == names
    assert all(df[c].dtype == np.float64 for c in names)
    for c in names:
        assert_array_equal(df[c].to_numpy(), npz[c], err_msg=c)
    assert df.attrs['units'] == dict(npz['units'])
    assert df.attrs['bag'] == str(bag)


def test_roll_tracking_run(tmp_path):
    exp = H.load(['run_in_s=0.2', 'measure_s=0.4', 'runs=1', 'seed=2'])
    bag = H.write_run(tmp_path / 'run01', exp, 1)
    df = to_dataframe(bag)
    assert len(df) == B.manifest(bag)['n_ticks'] == 300
    assert_frame_is_export(df, bag, tmp_path, EXPORT_COLUMNS)
    assert df.attrs['units']['x_s'] == 'rad' and df.attrs['units']['t'] == 's'
    assert df['t'].iloc[1] - df['t'].iloc[0] == pytest.approx(1 / 500)


def test_stick_perturbation_run(tmp_path):
    (bag,) = HW.write_session(tmp_path, 3, HW.spread_tests(1), holds=())
    df = to_dataframe(bag)
    spec = export_columns(B.read_records(bag))
    assert 'phase' in df.columns and 'sre1' in df.columns
    assert_frame_is_export(df, bag, tmp_path, spec)


def test_errors_are_one_line(tmp_path, monkeypatch):
    with pytest.raises(BagError, match='no such bag'):
        to_dataframe(tmp_path / 'none')
    exp = H.load(['run_in_s=0.2', 'measure_s=0.2', 'runs=1'])
    bag = H.write_run(tmp_path / 'run01', exp, 1)
    monkeypatch.setitem(sys.modules, 'pandas', None)  # import pandas raises ImportError
    with pytest.raises(BagError) as exc:
        to_dataframe(bag)
    assert str(exc.value) == ('to_dataframe needs pandas, which is not installed (pip '
                              'install pandas; or use nms bag export to .npz/.csv)')
