"""Property: whatever the experiment's settings, ``nms identify roll-tracking`` either
succeeds with finite results or fails with exit code 2 and one line -- never a traceback.

Settings drawn: runs 1-3, remnant on or off, a measurement of 0.5, 1, 1.5 or 2 multisine
periods, either disturbance off, a run-in of 0.2 s (the start-up transient fills the
window) or 10 s, the criterion and the variance. The runs are written from the in-process
reference simulation (helpers_bags) with a quarter-length multisine window (20.48 s,
SPEC's bins over 4: see helpers_bags.QUARTER_WINDOW_S; criterion whittle then has 35
remnant-only bins) so that two periods and a long run-in stay cheap; each configuration
and seed is simulated once per session (at most 12 simulations of 51 s, ~3 s each) and
every shorter run is cut from it. The corner cases are given as examples; hypothesis adds
9 draws (derandomised: the same ones in CI).
"""

import contextlib
import io
import json
import math
from pathlib import Path
import tempfile

from hypothesis import example, given, HealthCheck, settings, strategies as st
import pytest

import helpers_bags as H
from nms_nodes.cli import main

W = H.QUARTER_WINDOW_S
RUN_IN = (0.2, 10.0)
LONGEST = int(round((max(RUN_IN) + 2 * W) * 500))


def _finite(x) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _check_results(r: dict) -> None:
    for n, p in r['parameters'].items():
        assert _finite(p['value']) and _finite(p['sd']) and p['sd'] >= 0, (n, p)
    assert _finite(r['J'])
    for h in ('H_e', 'H_x'):
        for key in ('i_1', 'i_2'):
            for c in r[h][key]:
                assert _finite(c['re']) and _finite(c['im']), (h, key, c)
                assert _finite(c['var']) and c['var'] >= 0, (h, key, c)


@pytest.mark.slow
@settings(max_examples=9, deadline=None, derandomize=True,
          suppress_health_check=[HealthCheck.too_slow])
@given(runs=st.integers(1, 3), remnant=st.booleans(),
       periods=st.sampled_from([0.5, 1.0, 1.5, 2.0]),
       off=st.sampled_from([None, 'disturbance_i1', 'disturbance_i2']),
       run_in=st.sampled_from(RUN_IN), criterion=st.sampled_from(['spec', 'ml', 'whittle']),
       variance=st.sampled_from(['auto', 'runs', 'noise', 'pooled']))
@example(runs=1, remnant=False, periods=1.0, off=None, run_in=10.0, criterion='spec',
         variance='auto')
@example(runs=1, remnant=False, periods=2.0, off=None, run_in=0.2, criterion='ml',
         variance='auto')
@example(runs=3, remnant=False, periods=1.0, off=None, run_in=10.0, criterion='spec',
         variance='runs')
@example(runs=1, remnant=True, periods=1.0, off=None, run_in=0.2, criterion='spec',
         variance='runs')
@example(runs=2, remnant=True, periods=2.0, off=None, run_in=10.0, criterion='ml',
         variance='auto')
@example(runs=1, remnant=True, periods=0.5, off=None, run_in=10.0, criterion='spec',
         variance='auto')
@example(runs=1, remnant=True, periods=1.0, off=None, run_in=0.2, criterion='whittle',
         variance='auto')
@example(runs=2, remnant=False, periods=1.0, off=None, run_in=10.0, criterion='whittle',
         variance='auto')
@example(runs=2, remnant=True, periods=1.5, off='disturbance_i1', run_in=0.2,
         criterion='spec', variance='pooled')
def test_identify_succeeds_or_fails_in_one_line(runs, remnant, periods, off, run_in,
                                                 criterion, variance):
    sets = ['subject=subject4', f'runs={runs}', f'remnant={str(remnant).lower()}',
            f'run_in_s={run_in}', f'measure_s={periods * W!r}', *H.quarter_window()]
    if off:
        sets.append(f'{off}=false')
    whole = int(periods)
    expect = ('off' if off else 'too short' if whole < 1
              else 'noise-free' if criterion == 'whittle' and not remnant
              else 'run-to-run' if variance == 'runs' and (runs * whole < 2 or not remnant)
              else None)
    with tempfile.TemporaryDirectory() as d:
        H.write_runs(Path(d) / 'runs', sets, at_least=LONGEST)
        out = Path(d) / 'r.json'
        so, se = io.StringIO(), io.StringIO()
        with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
            code = main(['identify', 'roll-tracking', str(Path(d) / 'runs'), '--out', str(out),
                         '--criterion', criterion, '--variance', variance])
        err = se.getvalue()
        if expect is None:
            assert code == 0, err
            r = json.loads(out.read_text())
            _check_results(r)
            assert r['measurement']['periods_per_run'] == [whole] * runs
            assert r['noise_free'] is (not remnant)
        else:
            assert code == 2 and not out.exists() and so.getvalue() == ''
            assert err.startswith('nms: error: ') and err.count('\n') == 1, err
            assert expect in err, err
