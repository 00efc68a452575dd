"""Stick-perturbation sessions (SPEC A5) written as bags, without the node graph.

A session is an orchestrator output directory, one bag per run: the isometric calibration
holds first, then the tests. Each bag carries the topics of
``GRAPHS['hardware_perturbation']`` in the contract's layouts (raw CDR
``std_msgs/Float64MultiArray``, blocks of records per message) and a ``manifest.json``
with the fields the identification reads (experiment, run, seed, run_id, n_ticks, rate_hz,
aborted, config.subject_file, config.node_parameters).

The records of a test come from :func:`nms_nodes.science.perturbation.simulate_test` (the
arm, stick and activation noise integrated exactly); its EMG is synthesised here at the
raw rate (``ratio`` samples per servo tick, the activation held over the tick, a cardiac
channel with cross-feed), as the emg_acquisition node's model source does. A calibration
hold is the stick held at neutral with the activation the moment needs plus its coloured
fluctuation; its moment is the isometric one of the activation, ``isometric_gain * q_m``
(static: the arm's modes, above 50 rad/s, are far above the noise's 6 rad/s), plus the
force sensor's noise.
"""

from __future__ import annotations

import json
from pathlib import Path
import uuid

import numpy as np
from scipy import signal as sps

from helpers_bags import _blocks
from nms_msgs_py import (EMG_ENVELOPE, EMG_RAW, GRAPHS, PERTURBATION_STATE,
                         STICK_STATE, SUBJECT_STATE)
from nms_msgs_py.cdr import MultiArrayEncoder
from nms_nodes import config as C
from nms_nodes.science import emg
from nms_nodes.science import hardware_id as hi
from nms_nodes.science import params as P
from nms_nodes.science import perturbation as pt

RATE = P.RATE_HZ
STICK_T, PERT_T, SUBJ_T = '/nms/stick/state', '/nms/perturbation/state', '/nms/subject/state'
EMG_RAW_T, EMG_ENV_T, ARM_T = '/nms/emg/raw', '/nms/emg/envelope', '/nms/arm/state'
#: Calibration moments (Nm) and hold length (s) of a session.
HOLD_MOMENTS = tuple(np.linspace(-8.0, 8.0, 9))
HOLD_S = 4.0
#: A subject unlike SPEC A2's four (bench/hardware_id_mc.py's UNLIKE).
UNLIKE = dict(B_m=1.2, K_pec=3.0, B_c=4.0, I_a=0.12, K_e=30.0, K_c=300.0)


def model_subject(key) -> tuple[pt.ModelSubject, str]:
    """(model subject, subject file) of SPEC A2 subject ``key`` (1-4) or ``'unlike'``."""
    if key == 'unlike':
        return pt.ModelSubject(P.ArmParams(**UNLIKE), K_q=0.8, tau_q=0.1), 'unlike.yaml'
    path = C.config_dir() / 'subjects' / f'subject{key}.yaml'
    return pt.ModelSubject(P.ArmParams(**P.HARDWARE[int(key)])), str(path)


def _emg(sub: pt.ModelSubject, a: np.ndarray, ratio: int, rng, cardiac: bool):
    """(raw (n ratio, 7), cardiac (n ratio,)) at ratio x the servo rate from the activation
    a (n,), held over each tick."""
    fs = RATE * ratio
    exc = np.repeat(pt.excitation_of(sub, a), ratio, axis=0)
    card = emg.cardiac_signal(len(exc), fs, rng) if cardiac else np.zeros(len(exc))
    raw = emg.synthesize_emg(exc, fs, rng, gain_v=np.asarray(sub.emg_gain_v),
                             baseline_v=sub.baseline_v, cardiac=card,
                             crossfeed=np.asarray(sub.crossfeed) if cardiac else 0.0)
    return raw, card


def _topics(n: int, ratio: int, *, x_s, mode, status, phase, x_cmd, m_meas, meta, q_m, q_c,
            q_w, a, raw, card, score_from: int | None) -> dict[str, np.ndarray]:
    """Records of one run of n ticks ({topic: (records, size)}): the stick n + 1 (its
    final record), the others n, the raw EMG n ratio."""
    k = np.arange(n + 1, dtype=float)
    t = k / RATE
    st = np.zeros((n + 1, STICK_STATE.size))
    st[:, 0], st[:, 1] = k, t
    st[:, STICK_STATE.index['x_s']] = x_s[:n + 1]
    st[:, STICK_STATE.index['xd_s']] = hi.derivative(x_s[:n + 1], RATE)
    st[:, STICK_STATE.index['mode']] = mode[:n + 1]
    st[:, STICK_STATE.index['status']] = status[:n + 1]
    u = np.where(np.isnan(x_cmd), -meta[-1], x_cmd)[:n + 1]
    st[:, STICK_STATE.slice('u')] = u[:, None]
    st[:, STICK_STATE.slice('xs')] = np.concatenate([[x_s[0]], x_s[:n]])[:, None]
    pe = np.zeros((n, PERTURBATION_STATE.size))
    pe[:, 0], pe[:, 1] = k[:n], t[:n]
    pe[:, 2], pe[:, 3], pe[:, 4] = phase[:n], x_cmd[:n], m_meas[:n]
    pe[:, 5:] = meta
    su = np.zeros((n, SUBJECT_STATE.size))
    su[:, 0], su[:, 1] = k[:n], t[:n]
    su[:, 2], su[:, 3], su[:, 4], su[:, 5] = q_m[:n], q_c[:n], q_w[:n], a[:n]
    mid = 0.5 * (q_m[:n] + q_m[1:n + 1])
    su[:, SUBJECT_STATE.slice('qm')] = np.column_stack([q_m[:n], mid, mid, q_m[1:n + 1]])
    j = np.arange(n * ratio, dtype=float)
    er = np.full((n * ratio, EMG_RAW.size), np.nan)
    er[:, 0], er[:, 1] = j, j / (RATE * ratio)
    er[:, 2:2 + raw.shape[1]] = raw[:n * ratio]
    er[:, -1] = card[:n * ratio]
    sre = emg.smoothed_rectified(raw[:n * ratio], RATE * ratio)[::ratio]   # online: no
    en = np.full((n, EMG_ENVELOPE.size), np.nan)                           # cardiac removal
    en[:, 0], en[:, 1] = k[:n], t[:n]
    en[:, 2:2 + sre.shape[1]] = sre
    en[:, -1] = 0.0
    if score_from is not None:
        idx = [emg.CHANNELS.index(c) for c in emg.SCORE_CHANNELS]
        base = emg.base_level(sre[:score_from, idx], RATE)
        en[score_from:, -1] = emg.ErrorScore(base, RATE).step(sre[score_from:, idx])
    return {STICK_T: st, PERT_T: pe, SUBJ_T: su, EMG_RAW_T: er, EMG_ENV_T: en}


def hold_records(sub: pt.ModelSubject, moment: float, index: int, rng, *, ratio: int = 2,
                 hold_s: float = HOLD_S, cardiac: bool = True) -> dict:
    """One isometric calibration hold of ``moment`` (Nm) as records (phase 3)."""
    n = int(round(hold_s * RATE))
    arm, nz = sub.arm, sub.noise
    a = moment / pt.isometric_gain(arm) / sub.K_q + pt._coloured_sequence(
        n + 1, sub.activation_sd, RATE, rng, nz.omega_w, nz.zeta_w)
    sos = sps.butter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, fs=RATE, output='sos')
    q_ideal = sps.sosfilt(sos, a, zi=sps.sosfilt_zi(sos) * a[0])[0]
    q_c = sub.K_q * sps.lfilter([1.0 - np.exp(-1 / (RATE * sub.tau_q))],
                                [1.0, -np.exp(-1 / (RATE * sub.tau_q))], q_ideal,
                                zi=[np.exp(-1 / (RATE * sub.tau_q)) * q_ideal[0]])[0]
    q_w = pt._coloured_sequence(n + 1, nz.qw_sd / arm.m_max, RATE, rng, nz.omega_w,
                                nz.zeta_w)
    q_m = q_c + q_w
    m_meas = pt.isometric_gain(arm) * q_m + nz.v_sd * rng.standard_normal(n + 1)
    raw, card = _emg(sub, a, ratio, rng, cardiac)
    meta = [index, moment / P.LEVER_M, 0, 0, moment]
    return _topics(n, ratio, x_s=np.zeros(n + 1), mode=np.ones(n + 1),
                   status=np.zeros(n + 1), phase=np.full(n + 1, 3.0),
                   x_cmd=np.zeros(n + 1), m_meas=m_meas, meta=meta, q_m=q_m, q_c=q_c,
                   q_w=q_w, a=a, raw=raw, card=card, score_from=None)


def test_records(sub: pt.ModelSubject, spec: pt.TestSpec, rng, *, ratio: int = 2,
                 cardiac: bool = True) -> dict:
    """One SPEC A5 test as records (phases 0, 1, 2), from simulate_test."""
    rec = pt.simulate_test(sub, spec, rng, ideal_q_e=True, cardiac=False)
    tl = rec.timeline
    n = tl.n - 1
    phase = np.zeros(tl.n)
    phase[tl.start:tl.stop], phase[tl.stop:] = 1, 2
    raw, card = _emg(sub, rec.a, ratio, rng, cardiac)
    meta = [spec.index, spec.offset_force, spec.signal, spec.repetition,
            spec.offset_moment()]
    return _topics(n, ratio, x_s=rec.x_s, mode=tl.mode().astype(float),
                   status=np.zeros(tl.n), phase=phase, x_cmd=rec.x_cmd, m_meas=rec.m_s,
                   meta=meta, q_m=rec.q_m, q_c=rec.q_c, q_w=rec.q_w, a=rec.a, raw=raw,
                   card=card, score_from=tl.start)


def manifest_for(sub: pt.ModelSubject, subject_file: str, run: int, runs: int, seed: int,
                 n_ticks: int, ratio: int) -> dict:
    """The manifest fields of a run of the stick-perturbation graph that the
    identification reads."""
    arm = sub.arm
    return {
        'format': 'nms-run-manifest/2', 'experiment': 'hardware_perturbation',
        'run': run, 'run_name': f'run{run:02d}', 'runs': runs, 'seed': seed,
        'run_id': uuid.uuid4().hex, 'clock': 'lockstep', 'n_ticks': n_ticks,
        'rate_hz': RATE, 'aborted': None,
        'config': {
            'experiment': {'experiment': 'hardware_perturbation',
                           'subject': Path(subject_file).stem, 'stick': 1, 'seed': seed},
            'subject': {k: getattr(arm, k) for k in ('I_a', 'B_m', 'K_pec', 'B_c', 'K_e',
                                                     'K_c')},
            'subject_file': subject_file,
            'node_parameters': {
                'arm_plant': {'rate_hz': RATE, 'I_a': arm.I_a, 'B_m': arm.B_m,
                              'K_pec': arm.K_pec, 'B_c': arm.B_c, 'K_e': arm.K_e,
                              'K_c': arm.K_c, 'm_max': arm.m_max},
                'emg_acquisition': {'rate_hz': RATE, 'raw_rate_hz': RATE * ratio,
                                    'channels': list(emg.CHANNELS), 'source': 'model'},
                'nms_controller': {'K_q': sub.K_q, 'tau_q': sub.tau_q,
                                   'qw_sd_Nm': sub.noise.qw_sd},
                'stick_servo': {'rate_hz': RATE, 'force_sensor_noise_Nm': sub.noise.v_sd},
            }},
    }


def write_bag(bag: Path, records: dict[str, np.ndarray], manifest: dict | None, *,
              block: int = 8, types: dict[str, str] | None = None) -> Path:
    """A rosbag2 MCAP bag of ``records`` ({topic: (n, size)}, each in its contract layout
    unless ``types`` names another message type; blocks of ``block`` records per message,
    the raw EMG ``block`` ticks' worth) and its ``manifest.json``."""
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import get_typestore, Stores
    ts = get_typestore(Stores.ROS2_JAZZY)
    contract = {tp.name: tp for tp in GRAPHS['hardware_perturbation'].topics}
    msgs = []
    for topic, rows in records.items():
        lay = contract[topic].layout if topic in contract else STICK_STATE
        enc = MultiArrayEncoder(lay.label, rows.shape[1])
        size = 1 if topic == STICK_T else block
        if topic == EMG_RAW_T and len(records.get(PERT_T, ())):
            size = block * max(1, len(rows) // len(records[PERT_T]))
        for b in _blocks(rows, size):
            last = b if b.ndim == 1 else b[-1]
            msgs.append((int(1e9 * (last[1] + 1e-4)) + 1, topic, enc(b)))
    bag = Path(bag)
    with Writer(bag, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conns = {t: w.add_connection(t, (types or {}).get(t, 'std_msgs/msg/Float64MultiArray'),
                                     typestore=ts) for t in records}
        for t, topic, raw in sorted(msgs, key=lambda m: m[0]):
            w.write(conns[topic], t, raw)
    if manifest is not None:
        (bag / 'manifest.json').write_text(json.dumps(manifest, indent=1))
    return bag


def write_session(out: Path, key, tests: list[pt.TestSpec], *, seed: int = 1,
                  ratio: int = 2, holds=HOLD_MOMENTS, cardiac: bool = True,
                  edit=None) -> list[Path]:
    """A session of model subject ``key`` as ``out/runNN``: the holds, then ``tests``.
    ``edit(i, records, manifest)`` may change run i's (0-based) records and manifest in
    place before it is written (a clipped test, a missing topic)."""
    sub, subject_file = model_subject(key)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = len(holds) + len(tests)
    bags = []
    for i in range(runs):
        rng = np.random.default_rng([seed, i])
        if i < len(holds):
            recs = hold_records(sub, holds[i], i, rng, ratio=ratio, cardiac=cardiac)
        else:
            recs = test_records(sub, tests[i - len(holds)], rng, ratio=ratio,
                                cardiac=cardiac)
        man = manifest_for(sub, subject_file, i + 1, runs, seed, len(recs[PERT_T]), ratio)
        if edit is not None:
            edit(i, recs, man)
        bags.append(write_bag(out / f'run{i + 1:02d}', recs, man))
    return bags


def spread_tests(n: int, seed: int = 1) -> list[pt.TestSpec]:
    """n tests of SPEC A5's protocol order (seeded), every offset force once before any
    twice."""
    specs = pt.protocol(seed)
    by_rep: dict = {}
    for s in specs:
        by_rep.setdefault(s.offset_force, []).append(s)
    rounds = [[v[r] for v in by_rep.values()] for r in range(10)]
    chosen = [s for rnd in rounds for s in rnd][:n]
    return [pt.TestSpec(i, s.offset_force, s.signal, s.repetition)
            for i, s in enumerate(chosen)]
