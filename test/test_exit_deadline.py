"""A node's exit deadline (``process.exit_deadline``) and what the orchestrator makes of it."""
import signal
import subprocess
import sys

from nms_nodes.orchestrator.processes import exit_problems, Proc

# a node's teardown that hangs: with the GIL released (Python's timer ends the process with
# the node's exit code) or held (ctypes.PyDLL keeps it: only SIGALRM can end the process)
HANG = """
import ctypes, time, types
from nms_nodes.nodes.process import exit_deadline
node = types.SimpleNamespace(exit_code={code})
exit_deadline(node, 0.5)
{hang}
"""


def start(tmp_path, name, code=0, hang='time.sleep(30)'):
    log = tmp_path / f'{name}.log'
    popen = subprocess.Popen([sys.executable, '-c', HANG.format(code=code, hang=hang)],
                             stdout=subprocess.DEVNULL, stderr=log.open('w'))
    return Proc(name, popen, log)


def test_a_hung_teardown_ends_with_the_node_s_code_or_by_sigalrm_and_is_told_apart(tmp_path):
    procs = {'free': start(tmp_path, 'free'),
             'failed': start(tmp_path, 'failed', code=3),
             'gil': start(tmp_path, 'gil', hang='ctypes.PyDLL(None).sleep(30)')}
    try:
        for p in procs.values():
            p.popen.wait(timeout=20)
    finally:
        for p in procs.values():
            if p.popen.poll() is None:
                p.popen.kill()
                p.popen.wait()
    assert procs['free'].popen.returncode == 0
    assert procs['failed'].popen.returncode == 3
    assert procs['gil'].popen.returncode == -signal.SIGALRM
    # the stack of a hung teardown is in the node's log either way (faulthandler's thread)
    for p in procs.values():
        assert 'Timeout (0:00:00.500000)!' in p.log.read_text(), p.log.read_text()
    bad, hung = exit_problems(procs)
    assert bad == {'failed': 3} and hung == ['gil']
