"""``nms design``: how precise an identification can be, before running the experiment.

Everything comes from the experiment as it would run: the node parameters that
:func:`nms_nodes.config.node_parameters` builds (subject, stick, lever, disturbances, their
window, the remnant, the rate) and the measurement's whole multisine periods, each of
which adds as much information as another run.
"""

from __future__ import annotations

import math

import numpy as np

from nms_nodes.config import config_dir, Experiment, load_experiment, node_parameters
from nms_nodes.errors import ConfigError, IdentificationError
from nms_nodes.identify import excitation_problems, Model, model_of, model_problems
from nms_nodes.science.cramer_rao import bound, bound_error, design_text
from nms_nodes.science import whittle as wh
from nms_nodes.science.identification import check_free, FREE_DEFAULT
from nms_nodes.science.stability import closed_loop

__all__ = ['design_roll_tracking', 'identifiability_problems', 'parse_target',
           'whole_periods']


def parse_target(text) -> float:
    """``--target`` as a fraction: '0.15', '15%' and '15 %' are 0.15. A bare number above 1
    ('15') could be either: ConfigError suggesting '15%'."""
    raw = str(text).strip()
    pct = raw.endswith('%')
    num = raw[:-1].strip() if pct else raw
    try:
        value = float(num)
    except ValueError:
        raise ConfigError(f'--target {raw!r}: expected a percentage (15%) or a fraction '
                          f'(0.15)')
    if not math.isfinite(value):
        raise ConfigError(f'--target {raw!r}: expected a percentage (15%) or a fraction '
                          f'(0.15)')
    if not pct and value > 1:
        raise ConfigError(f'--target {raw!r} is ambiguous: write {raw}% for a percentage or '
                          f'{value / 100:g} for a fraction')
    frac = value / 100 if pct else value
    if not 0 < frac <= 1:
        raise ConfigError(f'--target {raw!r}: the relative precision must be above 0 and at '
                          f'most 100 %')
    return frac


def whole_periods(exp: Experiment, model: Model | None = None) -> tuple[int, float, float]:
    """(whole multisine periods in measure_s, the period s, the rest of measure_s not used
    s); a period of 0 when a disturbance is off."""
    model = model or model_of(node_parameters(exp), 'experiment', error=ConfigError)
    sine = model.i_1 or model.i_2
    if sine is None:
        return 0, 0.0, exp.values['measure_s']
    n = int(math.floor(exp.values['measure_s'] / sine.window + 1e-9))
    return n, sine.window, exp.values['measure_s'] - n * sine.window


def _problems(exp: Experiment) -> list[tuple[bool, str]]:
    """(whether it blocks the identification, one-line reason) for a planned experiment."""
    npar = node_parameters(exp)
    model = model_of(npar, 'experiment', error=ConfigError)
    v = exp.values
    out = []
    if model.noise_free:
        out.append((True, 'remnant is off (or its std is 0): noise-free runs fit exactly but '
                          'say nothing of the precision (the bound is zero); SPEC A4: results '
                          'are only meaningful with the remnant on'))
    exc = excitation_problems(model)
    out += [(True, e) for e in exc]
    periods, window, _ = whole_periods(exp, model)
    if not exc and periods < 1:
        out.append((True, f'measure_s={v["measure_s"]:g} is shorter than one period of the '
                          f'disturbances ({window:g} s): nothing to identify'))
    st = closed_loop(model.subject, model.stick, model.roll)
    if not st.stable:
        out.append((True, f'{exp.subject_path.stem} with stick {v["stick"]} is closed-loop '
                          f'unstable (largest real part {st.max_real:+.3f} 1/s): nothing to '
                          f'identify'))
    out += [(True, t) for t in model_problems(npar)]
    if v['runs'] * max(periods, 1) < 2:
        out.append((False, 'runs=1 with one period: no run-to-run scatter, so the variances '
                           'rest on the non-excited bins alone (--variance runs needs 2 or '
                           'more runs or periods)'))
    return out


def identifiability_problems(exp: Experiment) -> list[str]:
    """The reasons a planned experiment cannot be identified (or only with a caveat), each a
    one-line warning; empty when nothing stands in the way.

    Checked from the node parameters the experiment would run with: remnant off, a
    disturbance off, disturbances that cannot be told apart or resolved (windows, bins,
    amplitudes), measure_s shorter than one period, an unstable closed loop, an internal
    model that is not a copy of the arm and stick, and one run of one period.
    """
    return [text for _, text in _problems(exp)]


def design_roll_tracking(path=None, overrides=(), *, free: str | None = None,
                         target='15%', bandwidth: float = wh.BANDWIDTH,
                         remnant_family: str = wh.FAMILY) -> str:
    """Cramer-Rao bound of the roll-tracking identification for an experiment file: the
    text ``nms design roll-tracking`` prints.

    ``target``: the relative precision asked for, '15%' or 0.15 (:func:`parse_target`).
    Every setting counts: the bound is that of the node parameters the experiment would
    run with, for ``runs`` x the whole multisine periods in ``measure_s`` (a period more is
    worth a run more), with the remnant held over the step of ``rate_hz``. ConfigError
    (one line) where the experiment cannot be identified or the bound does not apply.
    The all-bin bound (criterion whittle, remnant-only bins up to ``bandwidth`` rad/s, the
    parameters of ``remnant_family`` estimated too) follows the two-input one.
    """
    target = parse_target(target)
    path = path or config_dir() / 'experiments' / 'roll_tracking.yaml'
    exp = load_experiment(path, overrides)
    try:
        names = check_free(free.split(',')) if free else FREE_DEFAULT
    except IdentificationError as exc:
        raise ConfigError(f'design: --free: {exc}')
    blocking = [t for stop, t in _problems(exp) if stop]
    if blocking:
        raise ConfigError(f'design: {blocking[0]}')
    model = model_of(node_parameters(exp), 'experiment', error=ConfigError)
    why = bound_error(model.subject)
    if why:
        raise ConfigError(f'design: {why}')
    runs = exp.values['runs']
    periods, window, unused = whole_periods(exp, model)
    try:
        b = bound(model.subject, model.stick, model.i_1, model.i_2, runs * periods,
                  free=names, roll=model.roll, h=1.0 / model.rate_hz)
    except np.linalg.LinAlgError:
        b = None
    if b is None or not np.all(np.isfinite(b.cr)):
        raise ConfigError('design: the Fisher information is singular: these parameters '
                          'cannot be told apart in this experiment')
    head = (f'{exp.subject_path.stem}, stick {exp.values["stick"]}, remnant_std '
            f'{model.subject.pilot.remnant_std:g} rad, {runs} runs x {periods} period'
            f'{"s" * (periods > 1)} of {window:g} s')
    tail = []
    if unused > 1e-9:
        tail.append(f'measure_s={exp.values["measure_s"]:g} s is not a whole number of '
                    f'{window:g} s periods: {periods} whole period{"s" * (periods > 1)} '
                    f'used, the last {unused:.6g} s not')
    if not (math.isfinite(bandwidth) and bandwidth > 0):
        raise ConfigError(f'design: --bandwidth {bandwidth!r}: expected a positive number of '
                          f'rad/s')
    if remnant_family not in wh.FAMILIES:
        raise ConfigError(f'design: --remnant-family {remnant_family!r}: one of '
                          f'{", ".join(wh.FAMILIES)}')
    try:
        wb = wh.bound(model.subject, model.stick, model.i_1, model.i_2, runs * periods,
                      free=names, roll=model.roll, bandwidth=bandwidth, family=remnant_family)
    except np.linalg.LinAlgError:
        wb = None
    if wb is None or not np.all(np.isfinite(wb.cr)):
        all_bin = ('All-bin bound (criterion whittle): the Fisher information is singular: '
                   'these parameters and the remnant family cannot be told apart')
    else:
        all_bin = design_text(wb, runs, target, periods=periods,
                              what=f'criterion whittle: {wb.n_bins} bins to {bandwidth:g} '
                                   f'rad/s, the {remnant_family} remnant fitted too; it '
                                   f'holds only if the remnant is of that family')
    return '\n'.join([head, design_text(b, runs, target, periods=periods), all_bin, *tail])
