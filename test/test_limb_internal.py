"""The model subject's internal-model families (issue 24's hypotheses): the muscle family
against its own integration and against the plant it is a model of; the configuration
that picks a family; the hypothesis test's classification."""

from dataclasses import replace
import math

import numpy as np
import pytest
from scipy.optimize import brentq

from nms_nodes import config as C
from nms_nodes.analysis.limb_learning import classify_ratios
from nms_nodes.science.limb import internal as IM
from nms_nodes.science.limb import subject as S
from nms_nodes.science.limb.params import (ActivationParams, FORCE_GENERATOR, LimbParams, MUSCLE,
                                           MuscleParams, PlantParams)
from nms_nodes.science.limb.plant import Plant

VL_FILE = C.config_dir() / 'experiments' / 'virtual_limb.yaml'
BELIEF = (0.5, 1.5, 0.4659)   # the default subject's believed inertia, damping, Coulomb
#: bursts along a practice trajectory (amplitude rising, duration falling) and off it
BURSTS = ((0.05, 0.6), (0.08, 0.4), (0.12, 0.25), (0.2, 0.15), (0.2, 0.1), (0.05, 1.0),
          (0.3, 0.08))
MUSCLE_SUBJECT = replace(S.SubjectParams(), internal_model='muscle')


def _direct(drive, dur, dt=IM._DT):
    return IM._simulate(np.asarray(drive, float), np.asarray(dur, float), *BELIEF,
                        LimbParams(), MuscleParams(), ActivationParams(), dt=dt)


def test_the_muscle_family_is_integrated_finely_enough_and_tabulated_closely():
    drive = np.array([0.05, 0.08, 0.12, 0.2, 0.3, 0.033]) * 70.0 / IM.reference_gain()
    dur = np.array([0.6, 0.4, 0.25, 0.15, 0.08, 1.3])
    fine = _direct(drive, dur, IM._DT / 2)
    assert np.max(np.abs(np.degrees(_direct(drive, dur) - fine))) < 0.01
    table = IM.muscle_end_angle(drive * IM.reference_gain(), 1.0, dur, *BELIEF)
    assert np.max(np.abs(np.degrees(table - fine))) < 0.1
    assert IM.reference_gain() == pytest.approx(1400.0 * 0.033, rel=0.01)  # SPEC B1: 33 mm


def test_the_muscle_family_is_monotone_and_still_below_friction():
    g = np.geomspace(5.0, 400.0, 60)
    ends = IM.muscle_end_angle(g, 0.1, 0.3, *BELIEF)
    assert np.all(np.diff(ends) >= 0.0) and ends[-1] > ends[0]
    ends = IM.muscle_end_angle(60.0, 0.1, np.geomspace(0.02, 1.5, 60), *BELIEF)
    assert np.all(np.diff(ends) >= 0.0)
    # 0.4 Nm of torque at rest (f_L(1.27) = 0.89) does not overcome 0.4659 Nm of Coulomb
    assert IM.muscle_end_angle(0.4 / 0.1 / 0.89, 0.1, 0.5, *BELIEF) == 0.0
    assert float(_direct([0.4 / 0.89 / IM.reference_gain()], [0.5])[0]) == 0.0


def _plant_end(actuator, amplitude, duration):
    pl = Plant(replace(PlantParams(), actuator=actuator))
    s, n = pl.rest_state(), 0
    while True:
        t = n / 75.0
        s, _ = pl.step(s, amplitude if t < duration else 0.0)
        n += 1
        if (t > duration + 0.2 and abs(s.omega) < 1e-3) or n > 2000:
            return s.theta


def _gain_to_reach(p, amplitude, duration, theta):
    return math.exp(brentq(lambda lg: float(S.model_end_angle(math.exp(lg), amplitude,
                                                              duration, p)) - theta,
                           math.log(0.47 / amplitude), 12.0))


def test_the_muscle_family_is_a_model_of_the_muscle_and_the_naive_one_is_not():
    """One gain explains the muscle plant's end angles across bursts to 7 % in the muscle
    family (what H1's subject learns is then one number); the naive family needs gains 20 %
    apart (they drift as practice changes the bursts). On the force generator the naive
    family is the closer in form (no force-velocity loss)."""
    spread = {}
    for act in (MUSCLE, FORCE_GENERATOR):
        for fam, p in (('naive', S.SubjectParams()), ('muscle', MUSCLE_SUBJECT)):
            g = [_gain_to_reach(p, a, d, _plant_end(act, a, d)) for a, d in BURSTS]
            spread[act, fam] = max(g) / min(g)
    assert spread[MUSCLE, 'muscle'] < 1.1 < 1.15 < spread[MUSCLE, 'naive']
    assert spread[MUSCLE, 'muscle'] ** 2 < spread[MUSCLE, 'naive']


def test_a_muscle_subject_plans_and_learns_through_its_family():
    p = MUSCLE_SUBJECT
    d = S.plan_duration(60.0, 0.15, math.radians(60.0), p)
    assert float(S.model_end_angle(60.0, 0.15, d, p)) == pytest.approx(math.radians(60.0),
                                                                       abs=1e-6)
    assert S.observed_gain(0.15, d, math.radians(60.0), p) == pytest.approx(60.0, rel=1e-6)
    # the families differ: the naive subject plans another duration for the same belief
    assert abs(S.plan_duration(60.0, 0.15, math.radians(60.0)) - d) > 0.01


def test_the_family_is_configuration():
    with pytest.raises(ValueError, match="internal_model='hill': must be one of naive, muscle"):
        S.SubjectParams(internal_model='hill')
    params = C.node_parameters(C.load_experiment(VL_FILE, ['domain_id=0', 'hypothesis=h1']))
    assert params['nms_controller']['limb_internal_model'] == 'muscle'
    params = C.node_parameters(C.load_experiment(VL_FILE, ['domain_id=0', 'hypothesis=h0']))
    assert params['nms_controller']['limb_internal_model'] == 'naive'
    params = C.node_parameters(C.load_experiment(VL_FILE, ['domain_id=0']))
    assert params['nms_controller']['limb_internal_model'] == 'naive'
    with pytest.raises(C.ConfigError, match='hypothesis'):
        C.load_experiment(VL_FILE, ['domain_id=0', 'hypothesis=h2'])


def test_a_subject_file_names_its_family(tmp_path):
    f = tmp_path / 's.yaml'
    f.write_text('internal_model: muscle\n')
    params = C.node_parameters(C.load_experiment(VL_FILE, ['domain_id=0',
                                                           f'limb_subject={f}']))
    assert params['nms_controller']['limb_internal_model'] == 'muscle'
    f.write_text('internal_model: hill\n')
    with pytest.raises(C.ConfigError, match="internal_model='hill': must be one of naive, "
                                            'muscle'):
        C.load_experiment(VL_FILE, ['domain_id=0', f'limb_subject={f}'])
    f.write_text('internal_model: 3\n')
    with pytest.raises(C.ConfigError, match='internal_model=3: must be a string'):
        C.load_experiment(VL_FILE, ['domain_id=0', f'limb_subject={f}'])


def test_the_classification_names_the_closer_reference():
    rng = np.random.default_rng(3)
    ref = {'h0': {'muscle': list(3.0 + 2.0 * rng.standard_normal(10))},
           'h1': {'muscle': list(9.0 + 2.0 * rng.standard_normal(10))}}
    r = classify_ratios(list(8.5 + 2.0 * rng.standard_normal(6)), ref, 'muscle')
    assert r['verdict'] == 'h1' and r['log_bayes_factor_h1_h0'] > 3.0
    r = classify_ratios(list(2.5 + 2.0 * rng.standard_normal(6)), ref, 'muscle')
    assert r['verdict'] == 'h0' and r['log_bayes_factor_h1_h0'] < -3.0
    # both ratios > 0 favour H1 against 0, yet the calibrated verdict is H0
    assert r['t_test_against_0']['mean'] > 0
    r = classify_ratios([1.0, 2.0], ref, 'force_generator')
    assert 'verdict' not in r and 'reference sessions of the force_generator' in r['problem']
