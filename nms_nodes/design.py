"""``nms design``: how precise an identification can be, before running the experiment."""

from __future__ import annotations

from nms_nodes.config import config_dir, load_experiment, node_parameters
from nms_nodes.errors import ConfigError
from nms_nodes.node_params import i1_signal, i2_signal
from nms_nodes.science.cramer_rao import bound, bound_error, design_text
from nms_nodes.science.identification import check_free, FREE_DEFAULT
from nms_nodes.science.stability import closed_loop

__all__ = ['design_roll_tracking']


def design_roll_tracking(path=None, overrides=(), *, free: str | None = None,
                         target: float = 0.15) -> str:
    """Cramer-Rao bound of the roll-tracking identification for an experiment file: the
    text ``nms design roll-tracking`` prints."""
    path = path or config_dir() / 'experiments' / 'roll_tracking.yaml'
    exp = load_experiment(path, overrides)
    npar = node_parameters(exp)
    i1, i2 = i1_signal(npar['stick_servo']), i2_signal(npar['pilot_display'])
    if i1 is None or i2 is None:
        raise ConfigError('design: both disturbances must be on (no excitation)')
    why = bound_error(exp.subject)
    if why:
        raise ConfigError(f'design: {why}')
    if not closed_loop(exp.subject, exp.stick).stable:
        raise ConfigError(f'design: {exp.subject_path.stem} with stick {exp.values["stick"]} '
                          f'is closed-loop unstable: nothing to identify')
    names = check_free(free.split(',')) if free else FREE_DEFAULT
    runs = exp.values['runs']
    b = bound(exp.subject, exp.stick, i1, i2, runs, free=names)
    return (f'{exp.subject_path.stem}, stick {exp.values["stick"]}, remnant_std '
            f'{exp.subject.pilot.remnant_std:g} rad\n' + design_text(b, runs, target))
