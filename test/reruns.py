"""The suite's reruns, each for an open defect named by its symptom (docs/safety.md, "What
the suite runs again"). A test fails at once on any other failure; a rerun is shown in the
summary (``R``, and ``rerun`` in the last line) so that CI reports how often it happened."""

import pytest

#: issue 21 (open): on this 2-core machine a viewer process of a person's session (the
#: display node, the pilot display) now and then gets no CPU, or no turn, for 2 s, and
#: supervision stops the session as a hang (2026-12-24: at least 4 of about 75 person
#: sessions in 6 runs of the person files)
SILENT_NODE = r'stopped responding \(no status for'
PERSON = pytest.mark.flaky(reruns=2, only_rerun=[SILENT_NODE])

#: issue 21 (open): a frozen best-effort viewer resumed, or the recorder starved on purpose,
#: beside a real-time or lock-step run on a loaded 2-core host: now and then the loop is
#: late for a quarter of a second (the rate guard), the recorder misses its 0.8 s status
#: or over UDP loses records (measured in the clean-clone CI of 2026-12-22: once each in
#: 975 tests; 1 of 8 runs of the frozen-viewer test alone, 2026-12-24)
LOADED_HOST = pytest.mark.flaky(reruns=2, only_rerun=[
    r'rate: \d+ of the last \d+ cycles late', r'recorder stopped responding',
    r'recorder fell behind'])

#: issue 21 (open): a graph tool joining the real-time graph (SCHED_FIFO loop, other tools
#: coming and going) does not always match a foreign node's endpoint, or the stick's, within
#: its 5 s (clean-clone CI: `nms param` once on 2026-12-24 morning, `nms topic pub` to a
#: foreign subscription once in the afternoon, each once in about 985 tests)
DISCOVERY = pytest.mark.flaky(reruns=2, only_rerun=[
    r'no subscription matched on ROS domain', r'not found on ROS domain'])

#: issue 21 (open): with the loop's nodes apart (``process_layout=apart``), a stopped arm's
#: full shared-memory port can hold the stick's send of its first safe sample (the known
#: limit in docs/safety.md): once 19.27 ms against the 19 ms of 9 periods and 1 ms in the
#: clean-clone CI of 2026-12-24 afternoon (1 in about 985 tests)
APART_SEND = pytest.mark.flaky(reruns=2, only_rerun=[r'first safe sample [\d.]+ ms after'])
