"""``nms design hardware``: the Cramer-Rao analysis of SPEC A5's test signal before a run.

For the experiment's subject (its subject file's hardware; K_q as the isometric calibration
makes it, ``hardware_id.expected_K_q``; tau_q the model subject's), recordings of the test
signal and its mirror image are simulated (:func:`~nms_nodes.science.perturbation.simulate_test`,
q_e as the estimation model sees it) and the Fisher information of one recording, averaged
over them, gives the bound: the sd of each of the six parameters SPEC A5 estimates, and
with K_e and K_c freed as well, whether those two could be estimated from the test signal
(SPEC A5 says they cannot; the bound says so or not, per subject, and the output states
which).

The experiment file's keys read: ``subject`` (default subject3), ``stick`` (1),
``offsets_n`` (SPEC A5's 13 forces), ``lever_m``, ``seed``. Without a file, the shipped
``config/experiments/hardware_perturbation.yaml`` if there is one, else SPEC A5's defaults.
"""

from __future__ import annotations

import numpy as np

from nms_nodes.errors import ConfigError

__all__ = ['design_hardware', 'IDENTIFIABLE_SD', 'verdict']

#: [choice] what "identifiable from one recording" means here: a Cramer-Rao sd (with all
#: eight free, so the trade-offs with the others are in it) below this fraction of the value.
IDENTIFIABLE_SD = 0.25
#: Simulated recordings the information is averaged over (per signal).
N_WINDOWS = 2


def _settings(path, overrides) -> tuple[dict, str]:
    from nms_nodes.config import config_dir, load_yaml, parse_override
    if path is None:
        cand = config_dir() / 'experiments' / 'hardware_perturbation.yaml'
        path = cand if cand.is_file() else None
    data = dict(load_yaml(path)) if path is not None else {}
    for text in overrides:
        key, value = parse_override(text)
        if '.' in key:
            raise ConfigError(f'--set {key}: design hardware takes top-level keys only')
        data[key] = value
    return data, str(path) if path is not None else 'SPEC A5 defaults'


def verdict(b, name: str) -> tuple[bool, str]:
    """(identifiable, one line) of parameter ``name`` at the bound ``b`` (all eight free)."""
    i = b.names.index(name)
    rel = b.sd[i] / abs(b.values[i])
    corr = np.abs(b.corr[i].copy())
    corr[i] = 0.0
    j = int(np.argmax(corr))
    ok = rel < IDENTIFIABLE_SD
    return ok, (f'{name}: sd {b.sd[i]:.3g} ({100 * rel:.0f} % of {b.values[i]:g}), largest '
                f'correlation {corr[j]:.2f} (with {b.names[j]}): '
                + ('IDENTIFIABLE' if ok else 'not identifiable')
                + f' from one recording (criterion: sd < {100 * IDENTIFIABLE_SD:.0f} % of '
                  f'the value)')


def _pooled_line(wins, truth: dict, cfg, n_rec: int) -> str:
    """The bound of K_q and tau_q pooled over the session (hardware_pooled): one value of
    each for all tests, each test's hardware its own."""
    from nms_nodes.science import hardware_pooled as hp
    sd, one = hp.pooled_bound(wins, truth, cfg, n_rec)
    parts = [f'{n} sd {s:.3g} ({100 * s / abs(truth[n]):.1f} % of {truth[n]:.3g}; one '
             f'recording: {100 * o / abs(truth[n]):.0f} %)' for n, s, o in zip(hp.POOLED, sd, one)]
    return (f'  pooled over the session (nms identify hardware: one K_q and tau_q for the '
            f'{n_rec} tests, the hardware per test): ' + ', '.join(parts))


def design_hardware(path=None, overrides=()) -> str:
    """The report of ``nms design hardware`` (text)."""
    from nms_nodes.config import load_subject
    from nms_nodes.science import hardware_id as hi
    from nms_nodes.science import perturbation as pt
    from nms_nodes.science.params import LEVER_M, StickParams
    data, where = _settings(path, overrides)
    subject = str(data.get('subject', 'subject3'))
    stick_no = data.get('stick', 1)
    lever = data.get('lever_m', LEVER_M)
    offsets = data.get('offsets_n', list(pt.OFFSET_FORCES_N))
    seed = data.get('seed', 1)
    if not isinstance(stick_no, int) or isinstance(stick_no, bool):
        raise ConfigError(f'{where}: stick={stick_no!r} must be 1, 2 or 3')
    if not isinstance(offsets, (list, tuple)) or not offsets or not all(
            isinstance(f, (int, float)) and not isinstance(f, bool) for f in offsets):
        raise ConfigError(f'{where}: offsets_n={offsets!r} must be a list of forces (N)')
    if not isinstance(lever, (int, float)) or not 0.05 <= lever <= 1.0:
        raise ConfigError(f'{where}: lever_m={lever!r} must be in [0.05, 1.0] m')
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ConfigError(f'{where}: seed={seed!r} must be an integer')
    subj, _, spath = load_subject(subject, stick_no)
    try:
        stick = StickParams.from_table(stick_no, lever=float(lever))
    except ValueError as exc:
        raise ConfigError(f'{where}: {exc}')
    model = pt.ModelSubject(subj.arm)
    truth = hi.truth_values(subj.arm, hi.expected_K_q(subj.arm), model.tau_q)
    force = float(np.median(offsets))     # a linear model: the force moves only the level
    wins = []
    for i in range(N_WINDOWS):
        for sg in pt.SIGNALS:
            rec = pt.simulate_test(model, pt.TestSpec(0, force, sg, i),
                                   np.random.default_rng([seed, i, sg + 1]), stick=stick,
                                   ideal_q_e=True, cardiac=False)
            tl = rec.timeline
            wins.append(hi.data_window(rec.x_s, rec.m_s, rec.q_e, tl.rate_hz, tl.start,
                                       tl.stop))
    cfg = hi.Config(fixed={'K_e': subj.arm.K_e, 'K_c': subj.arm.K_c}, m_max=subj.arm.m_max,
                    noise=model.noise)
    six = hi.design_bound(wins, truth, cfg, hi.FREE)
    eight = hi.design_bound(wins, truth, cfg, hi.ALL)
    n_rec = len(offsets) * len(data.get('signals', pt.SIGNALS)) * int(
        data.get('repetitions', pt.REPETITIONS))
    lines = [f'Cramer-Rao bound of one SPEC A5 test recording: {subj.name} ({spath}), stick '
             f'{stick_no}, offset {force:g} N; settings from {where}; Fisher information '
             f'averaged over {len(wins)} simulated recordings (both signals); noise '
             f'[choice]: m_max q_w {model.noise.qw_sd:g} Nm sd, v {model.noise.v_sd:g} Nm '
             f'per sample',
             f'The six SPEC A5 estimates (K_e = {subj.arm.K_e:g}, K_c = {subj.arm.K_c:g} '
             f'fixed):', six.text(),
             f'  over {n_rec} recordings the sd of a mean is about 1/{np.sqrt(n_rec):.1f} of '
             f'these',
             _pooled_line(wins, truth, cfg, n_rec),
             'All eight free (can the test signal identify K_e and K_c?):', eight.text()]
    cost = [f'{n} x{eight.sd[eight.names.index(n)] / six.sd[six.names.index(n)]:.2f}'
            for n in hi.FREE]
    lines.append('  freeing K_e and K_c multiplies the sds by: ' + ', '.join(cost))
    results = [verdict(eight, n) for n in ('K_e', 'K_c')]
    lines += [f'  {text}' for _, text in results]
    both = all(ok for ok, _ in results)
    none = not any(ok for ok, _ in results)
    lines.append(
        'SPEC A5 says K_e and K_c cannot be identified with this test signal: '
        + ('the bound AGREES for this subject.' if none else
           'the bound DISAGREES for this subject: ' + ('both are' if both else 'one is')
           + ' identifiable from one recording; they stay fixed as SPEC A5 prescribes.'))
    return '\n'.join(lines)
