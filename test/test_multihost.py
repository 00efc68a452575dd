"""One experiment's nodes on several hosts (``hosts:``), the hosts stood in for by network
namespaces joined by a veth pair: the stick servo and the arm plant in namespace A, the rest
and the orchestrator in namespace B, one graph over UDP on the veth. A node over ssh runs
under a real sshd in namespace A (Debian's openssh-server, which .ci/run installs); its
command line's remote part is also checked on its own."""

import json
import os
from pathlib import Path
import subprocess
import sys
import time

import numpy as np
import pytest

from nms_msgs_py import TOPICS
from nms_msgs_py import topic_by_name
from nms_nodes import bag as B
from nms_nodes import config as C
from nms_nodes.errors import ConfigError
from nms_nodes.graph import reference_simulation
from nms_nodes.orchestrator.experiment import CLOCK_PROBES
from nms_nodes.orchestrator.hosts import clock_sample, launcher, multihost, parse_host
from nms_nodes.orchestrator.processes import spawn

from test_estop import react_ns, safe_tail
from test_safety import assert_no_orphans, finish, LONG, node_pids, wait_for

SHORT = ('runs=1', 'run_in_s=0.5', 'measure_s=2.0')
ON_A = ('stick_servo', 'arm_plant')
# a new participant's discovery across the namespaces, on this loaded 2-CPU machine: up to
# Fast DDS's 3 s announcement period (a LOCALHOST one finds its peers by unicast at once)
ESTOP_TIMEOUT_S = 10.0


# ------------------------------------------------------------------ host specs and launchers
def test_host_specs_parse_and_bad_ones_are_refused():
    assert parse_host('local').spec == 'local'
    assert (parse_host('netns:lab_a').kind, parse_host('netns:lab_a').target) == \
        ('netns', 'lab_a')
    h = parse_host('ssh:pilot@display-pc.lab')
    assert (h.kind, h.target, h.same_kernel) == ('ssh', 'pilot@display-pc.lab', False)
    assert parse_host('netns:a').same_kernel
    for bad in ('', 'netns:', 'netns:a b', 'ssh:-oProxyCommand=x', 'ssh:', 'docker:x', 3,
                'ssh:a;rm'):
        with pytest.raises(ValueError):
            parse_host(bad)
    assert not multihost({}) and not multihost({'arm_plant': 'local'})
    assert multihost({'arm_plant': 'local', 'stick_servo': 'netns:a'})


def test_hosts_key_is_validated_with_one_line_errors():
    exp = C.load_experiment(None, ['hosts.stick_servo=netns:lab_a', 'hosts.recorder=local',
                                   'domain_id=3'])
    assert exp.values['hosts'] == {'stick_servo': 'netns:lab_a', 'recorder': 'local'}
    assert C.load_experiment(None, ['domain_id=3']).values['hosts'] == {}
    cases = {('hosts.stick=netns:a',): "--set: hosts: unknown node 'stick' (nodes of "
             'roll_tracking: stick_servo, arm_plant, nms_controller, pilot_display, recorder)',
             ('hosts.arm_plant=docker:a',): "--set: hosts.arm_plant: 'docker:a' is not local, "
             'netns:NAME or ssh:[USER@]HOST',
             ('hosts.recorder=ssh:lab',): "--set: hosts.recorder='ssh:lab': the recorder "
             'writes the bags here, so it runs on this machine (local or netns:NAME)',
             ('hosts.a.b=local',): '--set hosts.a.b: nested keys are '
             'nodes.<node>.<parameter> and hosts.<node>',
             ('hosts=3',): '--set: hosts must be a mapping, got 3'}
    for sets, msg in cases.items():
        with pytest.raises(ConfigError) as err:
            C.load_experiment(None, [*sets, 'domain_id=3'])
        assert str(err.value) == msg
        assert '\n' not in str(err.value)
    assert 'hosts (mapping, node: host' in C.describe_keys()


def test_launchers_local_and_netns():
    cmd, env = ['python', '-m', 'x'], {'A': '1'}
    assert launcher(parse_host('local'), cmd, env) == (cmd, env)
    assert launcher(parse_host('netns:lab_a'), cmd, env) == (
        ['ip', 'netns', 'exec', 'lab_a', 'python', '-m', 'x'], env)


def test_ssh_command_runs_the_node_with_its_files_and_environment(tmp_path):
    """The remote half of an ssh launch (the one string ssh hands to the remote shell), run
    by sh here: it writes the node's files under the remote directory and starts the
    command there with the experiment's environment, odd characters intact."""
    params = tmp_path / 'params' / 'arm_plant.yaml'
    params.parent.mkdir()
    text = "arm_plant:\n  ros__parameters:\n    note: \"it's $HOME; `x` \\\\ %s\"\n"
    params.write_text(text)
    profile = tmp_path / 'params' / 'fastdds.xml'
    profile.write_text('<profiles/>\n')
    probe = ('import os, sys; print(repr(open(sys.argv[1]).read())); '
             'print(os.environ["ROS_DOMAIN_ID"], os.environ["NMS_EXPERIMENT"], '
             'open(os.environ["FASTDDS_DEFAULT_PROFILES_FILE"]).read().strip(), '
             'os.environ.get("NMS_PARENT_PID"), os.environ.get("SECRET"))')
    cmd = [sys.executable, '-c', probe, str(params)]
    env = {'ROS_DOMAIN_ID': '7', 'NMS_EXPERIMENT': 'e1', 'SECRET': 'local only',
           'FASTDDS_DEFAULT_PROFILES_FILE': str(profile), 'NMS_PARENT_PID': '1'}
    remote = tmp_path / 'remote'
    argv, _ = launcher(parse_host('ssh:pilot@display-pc'), cmd, env,
                       {str(params): text, str(profile): profile.read_text()}, str(remote))
    assert argv[:-2] == ['ssh', '-tt', '-e', 'none', '-o', 'BatchMode=yes', '-o',
                         'ServerAliveInterval=1', '-o', 'ServerAliveCountMax=3']
    assert argv[-2] == 'pilot@display-pc'
    res = subprocess.run(['sh', '-c', argv[-1]], capture_output=True, text=True, timeout=30,
                         env={'PATH': os.environ['PATH']})
    assert res.returncode == 0, res.stderr
    lines = res.stdout.splitlines()
    assert lines[0] == repr(text)            # the parameters, byte for byte, read there
    # the experiment's variables, the profile written there; nothing else of this process
    assert lines[1] == '7 e1 <profiles/> None None'
    assert (remote / 'arm_plant.yaml').read_text() == text


def test_spawn_leaves_a_node_over_ssh_no_parent_pid(tmp_path, monkeypatch):
    """spawn starts ssh for a node over ssh (its parameters inside the command) and hands
    it no NMS_PARENT_PID: that pid means nothing on another host, where the node would stop
    at once (``die_with_parent``); it ends with its ssh session instead."""
    started = []

    class Popen:
        def __init__(self, argv, env, **kw):
            started.append((argv, env))
            self.pid = 1
    monkeypatch.setattr(subprocess, 'Popen', Popen)
    (tmp_path / 'params').mkdir()
    (tmp_path / 'logs').mkdir()
    procs = spawn(tmp_path, ['arm_plant', 'recorder'], {'arm_plant': {'experiment':
                                                                      'roll_tracking'}},
                  {'ROS_DOMAIN_ID': '5'}, 'e9', {'arm_plant': 'ssh:lab-pc'})
    (ssh, ssh_env), (local, local_env) = started
    assert ssh[0] == 'ssh' and ssh[-2] == 'lab-pc' and 'NMS_PARENT_PID' not in ssh[-1]
    assert 'NMS_EXPERIMENT=e9' in ssh[-1] and '/tmp/nms-e9/arm_plant.yaml' in ssh[-1]
    assert 'ros__parameters' in ssh[-1]  # the parameters travel in the command
    assert local[0] == sys.executable and local_env['NMS_PARENT_PID'] == str(os.getpid())
    assert procs['arm_plant'].host.kind == 'ssh' and procs['recorder'].host.kind == 'local'


def test_clock_sample_is_ntp_exact_for_symmetric_legs():
    """offset = other clock - ours exactly when both legs take as long; otherwise its error
    is half their difference, never more than half the round trip."""
    offset, leg, hold = 3_000_000, 400_000, 50_000  # ns
    t0 = 10 ** 18
    t1 = t0 + leg + offset
    t2 = t1 + hold
    t3 = t2 - offset + leg
    assert clock_sample(t0, t1, t2, t3) == (2 * leg, offset)
    slow_back = 900_000
    rtt, est = clock_sample(t0, t1, t2, t2 - offset + slow_back)
    assert rtt == leg + slow_back
    assert est == offset - (slow_back - leg) / 2 and abs(est - offset) <= rtt / 2


# ------------------------------------------------------------------ two namespaces
def _ip(*args, check=True):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=10,
                          check=check)


@pytest.fixture
def two_hosts():
    """Namespaces A and B joined by a veth pair (names and subnet unique to this test
    run), loopback up, multicast routed over the veth; every process left in them and
    the namespaces themselves removed at the end."""
    if os.geteuid() != 0:
        pytest.skip('multi-host test: needs root for ip netns (CI runs as root)')
    tag = f'{os.getpid() % 100000}{int(time.monotonic() * 1000) % 1000:03d}'
    a, b = f'nmsA{tag}', f'nmsB{tag}'
    va, vb = f'nv{tag}a', f'nv{tag}b'
    net = f'10.{200 + os.getpid() % 50}.{int(tag) % 250}'
    made = []
    try:
        for ns in (a, b):
            res = _ip('netns', 'add', ns, check=False)
            if res.returncode:
                pytest.skip(f'multi-host test: ip netns add not permitted here '
                            f'({res.stderr.strip()})')
            made.append(ns)
        _ip('link', 'add', va, 'type', 'veth', 'peer', 'name', vb)
        for ns, dev, ip in ((a, va, 1), (b, vb, 2)):
            _ip('link', 'set', dev, 'netns', ns)
            _ip('-n', ns, 'addr', 'add', f'{net}.{ip}/24', 'dev', dev)
            _ip('-n', ns, 'link', 'set', 'lo', 'up')
            _ip('-n', ns, 'link', 'set', dev, 'up')
            # DDS discovery is multicast (239.255.0.1): routed over the veth
            _ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)
        yield {'A': a, 'B': b, 'veth_a': va}
    finally:
        for ns in made:
            pids = _ip('netns', 'pids', ns, check=False).stdout.split()
            for pid in pids:  # only processes this test started live in its namespaces
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip('netns', 'del', ns, check=False)


def _tx_bytes(ns: str, dev: str) -> int:
    stats = json.loads(_ip('-n', ns, '-j', '-s', 'link', 'show', dev).stdout)
    return int(stats[0]['stats64']['tx']['bytes'])


def _in(ns: str, *cmd) -> list:
    return ['ip', 'netns', 'exec', ns, *cmd]


def _experiment(out: Path, domain_id: int, hosts: dict, *sets) -> list:
    args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out', str(out),
            '--set', f'domain_id={domain_id}']
    for s in (*sets, *(f'hosts.{n}=netns:{h}' for n, h in hosts.items())):
        args += ['--set', s]
    return args


@pytest.mark.ros
@pytest.mark.slow
def test_two_host_experiment_records_one_bag(two_hosts, tmp_path, domain_id):
    """The orchestrator in B, the stick and the arm in A: one bag with every topic, no
    record lost, each topic's planned count, the data bit for bit the in-process
    reference's; host A's clock measured against B's (the same kernel clock here: its
    offset within the probes' error); the stick's and the arm's data crossed the veth."""
    tx0 = _tx_bytes(two_hosts['A'], two_hosts['veth_a'])
    cmd = _in(two_hosts['B'], *_experiment(tmp_path, domain_id,
                                           {n: two_hosts['A'] for n in ON_A}, *SHORT))
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert sorted(p.name for p in tmp_path.glob('run*')) == ['run01']
    bag = tmp_path / 'run01'
    m = B.manifest(bag)
    assert m['records_lost'] == 0 and not m['aborted']
    for tp in TOPICS:
        st = m['topics'][tp.name]
        assert st['count'] == st['expected'] == tp.records_per_run(m['n_ticks']), tp.name
    assert {n: v['host'] for n, v in m['nodes'].items()} == {
        **{n: f'netns:{two_hosts["A"]}' for n in ON_A},
        **{n: 'local' for n in ('nms_controller', 'pilot_display', 'recorder')}}
    assert all(v['exit_code'] == 0 for v in m['nodes'].values()), m['nodes']
    a = m['hosts'][f'netns:{two_hosts["A"]}']
    assert a['nodes'] == list(ON_A) and a['samples'] >= CLOCK_PROBES
    assert abs(a['offset_ms']) < 5.0 and 0.0 < a['round_trip_ms'] < 100.0, a
    assert abs(a['offset_ms']) <= a['round_trip_ms'] / 2  # the same clock: within its bound
    local = m['hosts']['local']
    assert local['samples'] >= CLOCK_PROBES and abs(local['offset_ms']) < 5.0
    ref = reference_simulation(m['config']['node_parameters'], m['n_ticks'], m['seed'],
                               m['config']['experiment']['block_ticks'])
    got = B.read_records(bag)
    assert set(ref) == set(got) == {tp.name for tp in TOPICS}
    for topic, r in ref.items():
        assert r.shape == (topic_by_name(topic).records_per_run(m['n_ticks']),
                           topic_by_name(topic).layout.size), topic
        np.testing.assert_array_equal(got[topic], r, err_msg=topic)
    # over the network, not shared memory: A sent at least what the recorder got from it
    from_a = sum(m['topics'][t]['bytes'] for t in ('/nms/stick/state', '/nms/arm/state'))
    assert _tx_bytes(two_hosts['A'], two_hosts['veth_a']) - tx0 >= from_a
    print(f'host A clock offset {a["offset_ms"] * 1e3:.1f} us, round trip '
          f'{a["round_trip_ms"]:.3f} ms ({a["samples"]} probes)')


#: The guards widened for this test alone: its loop nodes run with normal scheduling
#: (rt_priority=0, above) on the two CPUs both "hosts" share, and with the shipped guards
#: the run was stopped before the e-stop came (2026-12-22). A known limit, in the issue's
#: note: real time with a person needs rt_priority, which this set-up cannot give.
NORMAL_SCHEDULING_GUARDS = ('nodes.stick_servo.watchdog_cycles=100',
                            'nodes.stick_servo.rate_fault_fraction=1.0')


@pytest.mark.ros
@pytest.mark.slow
def test_estop_from_the_orchestrators_host_stops_a_stick_on_another(two_hosts, tmp_path,
                                                                    domain_id):
    """nms estop in B, the stick servo in A (its local port, a socket of A's namespace, is
    out of reach): the stop goes over /nms/estop, the stick acknowledges, brakes to rest on
    the wire, and the run ends with the reason, the braking in the bag.

    The loop nodes run at normal priority (rt_priority=0): with four SCHED_FIFO loop nodes
    on the two CPUs that both "hosts" share here, the new participant's discovery took ~10 s
    (docs/multihost.md); separate hosts do not share their CPUs."""
    cmd = _in(two_hosts['B'], *_experiment(tmp_path, domain_id,
                                           {n: two_hosts['A'] for n in ON_A}, *LONG,
                                           'clock=realtime', 'rt_priority=0',
                                           *NORMAL_SCHEDULING_GUARDS))
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        def recording():
            assert proc.poll() is None, proc.communicate()
            return len(node_pids(tmp_path)) == 5 and sum(
                f.stat().st_size for f in (tmp_path / 'run01').glob('*.mcap')) >= 300_000
        wait_for(recording, 90, 'the run to be recording')
        reason = 'multi-host stop'
        res = subprocess.run(_in(two_hosts['B'], sys.executable, '-m', 'nms_nodes.cli',
                                 'estop', '--domain-id', str(domain_id), '--reason', reason,
                                 '--timeout', str(ESTOP_TIMEOUT_S)),
                             capture_output=True, text=True, timeout=30)
        assert res.returncode == 0, res.stdout + res.stderr
        assert 'acknowledged' in res.stdout and 'via /nms/estop' in res.stdout, res.stdout
        print(res.stdout.strip())
        rc, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 1 and f'emergency stop: {reason}' in err, err
    bag = tmp_path / 'run01'
    m = B.manifest(bag)
    assert m['estop']['request_reason'] == reason and m['safe_state']['at_rest']
    # normal scheduling (see above): the braking's pace is not this test's subject
    safe_tail(bag, 'realtime', paced=False)
    # the request is stamped before the new participant's discovery, which is most of this
    after = react_ns(bag, m['estop']['request_stamp_ns'], paced=False)
    assert 0 < after < ESTOP_TIMEOUT_S * 1e9, f'{after / 1e6:.1f} ms to the safe state'
    assert_no_orphans(tmp_path)
    print(f'e-stop across hosts: {after / 1e6:.1f} ms from the request (discovery '
          f'included) to the first safe sample')


# ------------------------------------------------------------------ a node placed by ssh
@pytest.fixture
def sshd(two_hosts, tmp_path):
    """A real sshd (Debian's openssh-server, installed by .ci/run) in namespace A on port
    2222, root's key of this test only; ``ssh`` on PATH is a wrapper that gives the client
    the test's config (port, key, no host-key prompt): the launcher's ssh command line is
    otherwise the one a lab's runs."""
    import shutil
    sshd_bin = shutil.which('sshd') or '/usr/sbin/sshd'
    if not Path(sshd_bin).exists():
        pytest.skip('multi-host ssh test: no sshd (apt-get install openssh-server)')
    d = tmp_path / 'ssh'
    d.mkdir()
    for key in ('host', 'client'):
        subprocess.run(['ssh-keygen', '-q', '-t', 'ed25519', '-N', '', '-f', str(d / key)],
                       check=True)
    (d / 'authorized_keys').write_text((d / 'client.pub').read_text())
    os.chmod(d / 'authorized_keys', 0o600)
    net = _ip('-n', two_hosts['A'], '-j', 'addr', 'show', two_hosts['veth_a']).stdout
    addr = next(a['local'] for a in json.loads(net)[0]['addr_info'] if a['family'] == 'inet')
    (d / 'sshd_config').write_text(
        f'Port 2222\nListenAddress {addr}\nHostKey {d}/host\nPidFile {d}/sshd.pid\n'
        f'AuthorizedKeysFile {d}/authorized_keys\nPermitRootLogin prohibit-password\n'
        'StrictModes no\nUsePAM no\nPasswordAuthentication no\n'
        'KbdInteractiveAuthentication no\n')
    Path('/run/sshd').mkdir(exist_ok=True)  # sshd's privilege-separation directory
    server = subprocess.Popen(_in(two_hosts['A'], sshd_bin, '-D', '-e', '-f',
                                  str(d / 'sshd_config')), stderr=subprocess.PIPE, text=True)
    (d / 'config').write_text(
        f'Host {addr}\n  Port 2222\n  IdentityFile {d}/client\n  IdentitiesOnly yes\n'
        '  StrictHostKeyChecking no\n  UserKnownHostsFile /dev/null\n  LogLevel ERROR\n')
    bindir = d / 'bin'
    bindir.mkdir()
    (bindir / 'ssh').write_text(f'#!/bin/sh\nexec {shutil.which("ssh")} -F {d}/config "$@"\n')
    os.chmod(bindir / 'ssh', 0o755)
    env = {**os.environ, 'PATH': f'{bindir}:{os.environ["PATH"]}'}
    try:
        wait_for(lambda: subprocess.run(
            _in(two_hosts['B'], 'ssh', addr, 'true'), env=env, capture_output=True,
            timeout=10).returncode == 0, 20, 'sshd to accept the key')
        yield {'addr': addr, 'env': env}
    finally:
        server.terminate()
        server.wait(10)


@pytest.mark.ros
@pytest.mark.slow
def test_a_node_placed_by_ssh_records_its_clock_its_bag_and_takes_the_estop(
        two_hosts, sshd, tmp_path, domain_id):
    """hosts: arm_plant on ssh:root@A (a real sshd in namespace A), the rest and the
    orchestrator in B. The arm runs there (started by sshd, not by the orchestrator), its
    host's clock offset is in the manifest, the bag is complete; then a long run is stopped
    by nms estop from B, and the arm's ssh session ends with the experiment."""
    target = f'ssh:root@{sshd["addr"]}'

    def experiment(out, *sets):
        args = [sys.executable, '-m', 'nms_nodes.cli', 'experiment', '--out', str(out)]
        for x in (f'domain_id={domain_id}', f'hosts.arm_plant={target}', *sets):
            args += ['--set', x]
        return _in(two_hosts['B'], *args)
    res = subprocess.run(experiment(tmp_path / 'short', *SHORT), env=sshd['env'],
                         capture_output=True, text=True, timeout=180)
    assert res.returncode == 0, res.stderr
    m = B.manifest(tmp_path / 'short' / 'run01')
    assert m['nodes']['arm_plant']['host'] == target and not m['aborted']
    assert m['records_lost'] == 0
    assert all(t['count'] == t['expected'] for t in m['topics'].values()), m['topics']
    h = m['hosts'][target]
    assert h['nodes'] == ['arm_plant'] and h['samples'] >= CLOCK_PROBES
    assert abs(h['offset_ms']) <= h['round_trip_ms'] / 2 + 1.0, h  # one kernel's clock
    # the remote node's pid is its host's: the arm ran under sshd in A, not under us
    remote = m['nodes']['arm_plant']['remote_pid']
    assert remote and remote != m['nodes']['arm_plant']['pid']
    # a long run stopped by nms estop from B, over DDS (the stick's port is B's)
    out = tmp_path / 'long'
    proc = subprocess.Popen(experiment(out, *LONG), env=sshd['env'],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        wait_for(lambda: proc.poll() is None and sum(
            f.stat().st_size for f in (out / 'run01').glob('*.mcap')) >= 200_000
            if (out / 'run01').is_dir() else False, 90, 'the long run to record')
        res = subprocess.run(_in(two_hosts['B'], sys.executable, '-m', 'nms_nodes.cli',
                                 'estop', '--domain-id', str(domain_id), '--reason',
                                 'ssh host stop', '--timeout', str(ESTOP_TIMEOUT_S)),
                             capture_output=True, text=True, timeout=30)
        assert res.returncode == 0 and 'acknowledged' in res.stdout, res.stdout + res.stderr
        rc, err = finish(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 1 and 'emergency stop: ssh host stop' in err, err
    m = B.manifest(out / 'run01')
    assert m['estop']['request_reason'] == 'ssh host stop'
    # the arm's session ended with the experiment: nothing of it left in A
    left = _ip('netns', 'pids', two_hosts['A'], check=False).stdout.split()
    cmds = [Path(f'/proc/{p}/cmdline').read_bytes() for p in left
            if Path(f'/proc/{p}/cmdline').exists()]
    assert not [c for c in cmds if b'nms_nodes.nodes' in c], cmds
