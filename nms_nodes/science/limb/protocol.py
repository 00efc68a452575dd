"""Study B's trial schedule (SPEC B4): 4 blocks x 69 trials, probes and dynamics switches."""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from nms_nodes.science.limb.params import ACTUATORS, other_actuator, ProtocolParams

__all__ = ['FAR', 'KINDS', 'NEAR', 'schedule', 'STANDARD', 'SWITCH', 'totals', 'trial_kind',
           'TrialSpec']

STANDARD, NEAR, FAR, SWITCH = 'standard', 'near', 'far', 'switch'
KINDS = (STANDARD, NEAR, FAR, SWITCH)


@dataclass(frozen=True)
class TrialSpec:
    """One scheduled trial.

    index : 0-based position in the session; block, trial : 1-based; kind : one of KINDS;
    target : target angle (rad); actuator : the actuator in the loop on this trial.
    """

    index: int
    block: int
    trial: int
    kind: str
    target: float
    actuator: str


def trial_kind(trial: int, params: ProtocolParams = ProtocolParams()) -> str:
    """Kind of the 1-based ``trial`` of a block."""
    if trial in params.switch_trials:
        return SWITCH
    if trial % params.probe_every == 0:
        nth = trial // params.probe_every          # 1, 2, 3, ... probe of the block
        return NEAR if (nth % 2 == 1) == params.near_first else FAR
    return STANDARD


def schedule(group: str, params: ProtocolParams = ProtocolParams()) -> list[TrialSpec]:
    """The session's trials for a group practising with actuator ``group`` (SPEC B4).

    Probes move the target to near or far for one trial; switch trials swap the actuator
    silently, target standard.
    """
    if group not in ACTUATORS:
        raise ValueError(f'group must be one of {ACTUATORS}, got {group!r}')
    bad = [s for s in params.switch_trials
           if not 1 <= s <= params.trials_per_block or s % params.probe_every == 0]
    if bad:
        raise ValueError(f'switch trials {bad} are outside the block or on a probe trial')
    targets = {STANDARD: params.standard, SWITCH: params.standard, NEAR: params.near,
               FAR: params.far}
    out: list = []
    for b in range(1, params.blocks + 1):
        for i in range(1, params.trials_per_block + 1):
            kind = trial_kind(i, params)
            act = other_actuator(group) if kind == SWITCH else group
            out.append(TrialSpec(len(out), b, i, kind, targets[kind], act))
    return out


def totals(trials) -> dict:
    """Number of trials of each kind."""
    c = Counter(t.kind for t in trials)
    return {k: c.get(k, 0) for k in KINDS}
