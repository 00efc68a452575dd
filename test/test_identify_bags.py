"""The test helper that writes runs without the node graph (helpers_bags): its bags are the
recorder's and its manifests the orchestrator's, and a cached long run cut short is the
short run."""

import numpy as np
from numpy.testing import assert_array_equal

import helpers_bags as H
from nms_msgs_py import TOPICS
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes import graph as G


def test_a_shorter_run_is_the_prefix_of_a_longer_one():
    """The cache cuts one long simulation to each length asked for: that is exactly the
    shorter simulation (remnant on, so the seeded noise is part of it)."""
    params = C.node_parameters(H.load(['seed=7']))
    short = G.reference_simulation(params, 300, 7)
    cut, _ = H.records(params, 300, 7, at_least=700)
    assert set(cut) == set(short)
    for topic in short:
        assert_array_equal(cut[topic], short[topic], err_msg=topic)
    # a noise-free run is the same for every seed, so the cache shares it
    off = C.node_parameters(H.load(['remnant=false']))
    assert H.noise_free(off) and not H.noise_free(params)
    a = G.reference_simulation(off, 200, 1)
    b, _ = H.records(off, 200, 2, at_least=400)
    for topic in a:
        assert_array_equal(a[topic], b[topic], err_msg=topic)


def test_written_bag_reads_back_as_the_simulation_in_the_graph_s_blocks(tmp_path):
    """Every record comes back bit for bit through nms' reader; each topic has as many
    messages as the graph's blocks make; control and status are recorded as the recorder
    records them; ``nms bag info`` reads it."""
    from rosbags.rosbag2 import Reader
    exp = H.load(['run_in_s=0.4', 'measure_s=1.0', 'runs=1', 'seed=3'])
    bag = H.write_run(tmp_path / 'run01', exp, 1)
    params = C.node_parameters(exp)
    ref = G.reference_simulation(params, exp.n_ticks, 3)
    got = B.read_records(bag)
    for tp in TOPICS:
        assert_array_equal(got[tp.name], ref[tp.name], err_msg=tp.name)
    sizes = G.message_blocks(params, exp.values['block_ticks'])
    with Reader(bag) as r:
        counts = {c.topic: c.msgcount for c in r.connections}
        types = {c.topic: c.msgtype for c in r.connections}
    for tp in TOPICS:
        n = len(ref[tp.name])
        assert counts[tp.name] == -(-n // sizes.get(tp.name, 1)), tp.name
        assert types[tp.name] == tp.msg_type
    assert counts['/nms/control'] == 2 and types['/nms/status'] == 'std_msgs/msg/String'
    assert 'subject3_stick1' in B.info(bag) and f'{exp.n_ticks} ticks' in B.info(bag)


def test_manifest_is_the_orchestrator_s(tmp_path):
    """The manifest is written by the orchestrator's writer with what identify reads: the
    run's numbering and seed, measurement, the recorder's counts of the bag's records, and
    the configuration with every node's parameters."""
    exp = H.load(['run_in_s=0.2', 'measure_s=0.4', 'runs=2', 'seed=5'])
    bags = H.write_runs(tmp_path, ['run_in_s=0.2', 'measure_s=0.4', 'runs=2', 'seed=5'])
    assert [b.name for b in bags] == ['run01', 'run02']
    for r, bag in enumerate(bags, 1):
        m = B.manifest(bag)
        assert (m['run'], m['seed'], m['run_name']) == (r, 5 + r - 1, bag.name)
        assert m['measurement'] == {'start_s': 0.2, 'duration_s': 0.4}
        assert m['n_ticks'] == exp.n_ticks and m['aborted'] is None
        assert m['config']['node_parameters'] == C.node_parameters(exp)
        assert m['config']['subject'] == exp.subject_values
        recs = B.read_records(bag)
        for tp in TOPICS:
            assert m['topics'][tp.name]['count'] == len(recs[tp.name])
            assert m['topics'][tp.name]['expected'] == tp.records_per_run(exp.n_ticks)
        assert m['records_lost'] == 0 and np.isfinite(m['realtime_factor'])


def test_runs_with_the_same_data_are_refused(tmp_path):
    """Two experiments with the same seed and configuration record the same remnant: their
    runs are distinct recordings (find_bags takes them) but one realisation of the noise,
    so identify refuses them, naming both, instead of understating the variance."""
    import pytest
    from nms_nodes import cli
    sets = H.quarter_window() + ['runs=2', 'run_in_s=2.0', 'measure_s=20.48']
    H.write_runs(tmp_path / 'a', sets)
    H.write_runs(tmp_path / 'b', sets)
    assert len(B.find_bags([tmp_path / 'a', tmp_path / 'b'])) == 4
    with pytest.raises(Exception) as info:
        from nms_nodes.identify import load_runs
        load_runs(B.find_bags([tmp_path / 'a', tmp_path / 'b']))
    assert 'hold the same data (the same seed 1 and configuration)' in str(info.value)
    out = tmp_path / 'r.json'
    assert cli.main(['identify', 'roll-tracking', str(tmp_path / 'a'), str(tmp_path / 'b'),
                     '--out', str(out)]) == 2
    assert not out.exists()
