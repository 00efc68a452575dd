"""The learning model fitted to each session (``nms analyze virtual-limb --fit-learning``).

From one session's recorded trials (a person's or a model subject's: only the samples and
the task's trial table are used, never the model subject's record), per completed trial in
schedule order:

- the primary movement: from the limb's release to its stop, or, where a corrective
  submovement is detected (SPEC B5's detector), to the activation minimum before it;
- where it ended for the subject: the stop; where corrected, the stop the subject
  predicted when it decided to correct [choice, SPEC B6's subject]: the internal model's
  coast from the first frame after the burst at which the limb's speed (frame
  differences, as the subject sees it) fell below ``correction_fraction`` of its peak
  (else SPEC B5's re-simulated stop). The model subject learns from that prediction; the
  re-simulated stop of the real plant differs from it by 8 deg (sd, 121 corrected trials of
  a force-generator session), enough to halve the fast state's retention in the fit;
- its equivalent rectangular burst (:func:`~nms_nodes.science.limb.learning.
  equivalent_burst`);
- the belief ``y`` and the error ``e`` (:mod:`nms_nodes.science.limb.learning`).

Then the two-rate fit and the vigor fit, each with its Fisher-information standard errors
and its undetermined parameters; the fitted curves are drawn over the data.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from nms_nodes.science.limb import learning as L
from nms_nodes.science.limb.params import ExcitationParams
from nms_nodes.science.limb.subject import SubjectParams

__all__ = ['analysis_model', 'classify_ratios', 'compare_hypotheses', 'fit_session',
           'fit_sessions', 'hypothesis_likelihoods', 'hypothesis_lines', 'learning_figures',
           'learning_lines', 'learning_table', 'ratios_by_group', 'reference_ratios',
           'session_series']


def analysis_model() -> SubjectParams:
    """What the fit assumes of a subject it reads: the shipped model subject's
    (``config/limb_subjects/limb_subject1.yaml``) believed limb (SPEC B1's inertia and
    friction) and correction rule, a naive internal model. **[choice]** A person's session
    is read with the same assumptions; a model subject's with its own."""
    from dataclasses import replace
    from nms_nodes.config import load_limb_subject
    return replace(SubjectParams(**load_limb_subject('limb_subject1')), internal_model='naive')


def session_series(sd, params=None, excitation: ExcitationParams = ExcitationParams(),
                   model: SubjectParams | None = None,
                   fit: L.FitParams = L.FitParams()) -> dict:
    """Per completed trial (schedule order): practice, kind, target, the primary movement's
    end, its equivalent burst, y and e (see the module docstring); ``model``: the subject's
    believed limb and correction rule (default :func:`analysis_model`)."""
    model = model or analysis_model()
    from nms_nodes.analysis.virtual_limb import (AnalysisParams, completed_rows,
                                                 detect_correction)
    params = params or AnalysisParams()
    tr, s = sd.trials, sd.samples
    t = np.asarray(s['t'], float)
    exc = np.asarray(s['excitation'], float)
    theta = np.asarray(s['theta'], float)
    plant = sd.plant_params()
    offset = L.rest_offset(sd.femg_rest, sd.femg_mvc, sd.thresh_factor)
    cols: dict = {k: [] for k in ('practice', 'kind', 'target', 'stop', 'corrected',
                                  'onset', 'amplitude', 'duration', 'rms')}
    for r in completed_rows(sd):
        # the re-simulation (the muscle's is costly) only where the prediction has no answer
        det = detect_correction(sd, int(r), plant, params, resimulate=False)
        end_t = float(tr['t_stop'][r])
        stop = float(tr['theta_end'][r])
        if det['detected'] and math.isfinite(det['activation_min_t']):
            end_t = det['activation_min_t']
        i0 = int(np.searchsorted(t, float(tr['t_free'][r]) - 1e-9))
        i1 = int(np.searchsorted(t, end_t + 1e-9))
        b = L.equivalent_burst(t[i0:i1], exc[i0:i1], excitation, fit, offset)
        if det['detected']:
            pred = (L.predicted_stop(t[i0:i1], theta[i0:i1], b['onset'] + b['duration'],
                                     model) if math.isfinite(b['duration']) else math.nan)
            if math.isfinite(pred):
                stop = pred
            elif math.isfinite(det['activation_min_t']):
                resim = detect_correction(sd, int(r), plant, params)['theta_resim']
                if math.isfinite(resim):
                    stop = resim
        cols['practice'].append(int(tr['index'][r]))
        cols['kind'].append(str(tr['kind'][r]))
        cols['target'].append(float(tr['target'][r]))
        cols['stop'].append(stop)
        cols['corrected'].append(bool(det['detected']))
        for k in ('onset', 'amplitude', 'duration', 'rms'):
            cols[k].append(b[k])
    out = {k: np.asarray(v) for k, v in cols.items()}
    y, z = L.log_gains(out['amplitude'], out['duration'], out['target'], out['stop'], model)
    out['y'], out['z'], out['e'] = y, z, z - y
    return out


def fit_session(sd, params=None, excitation: ExcitationParams = ExcitationParams(),
                model: SubjectParams | None = None, fit: L.FitParams = L.FitParams()
                ) -> dict:
    """The two-rate and vigor fits of one session (JSON-ready but for the series arrays)."""
    ser = session_series(sd, params, excitation, model, fit)
    res: dict = {'subject': sd.subject, 'group': sd.group, 'series': ser,
                 'trials': int(ser['practice'].size),
                 'trials_without_burst': int(np.sum(~np.isfinite(ser['amplitude'])))}
    try:
        res['two_rate'] = L.fit_two_rate(ser['y'], ser['e'], fit)
    except ValueError as exc:
        res['two_rate_problem'] = str(exc)
    try:
        res['vigor'] = L.fit_vigor(ser['practice'], ser['amplitude'], fit)
    except ValueError as exc:
        res['vigor_problem'] = str(exc)
    return res


def hypothesis_likelihoods(sd, params=None, excitation: ExcitationParams = ExcitationParams(),
                           model: SubjectParams | None = None,
                           fit: L.FitParams = L.FitParams()) -> dict:
    """The two-rate model fitted to one session under each internal-model family
    (:data:`~nms_nodes.science.limb.internal.INTERNAL_MODELS`: H0 naive, H1 muscle), and the
    maximum log-likelihood of what both explain: the log durations of the trials' bursts.

    Each family reads the same bursts, targets and stops as other beliefs ``y`` and errors
    ``e``, so the fits' own likelihoods (of ``y``) do not compare; the durations do: with
    Gaussian motor noise in ``y``, ``ln p(ln D) = ln p(y) + ln |dy / d ln D|`` at each
    trial (the amplitude and the target given), the derivative by central differences of
    the family's inverse. The families have as many parameters, so the difference of the
    log-likelihoods is the log of the likelihood ratio and half the AIC difference."""
    from nms_nodes.science.limb.internal import INTERNAL_MODELS
    from dataclasses import replace
    model = model or analysis_model()
    ser = session_series(sd, params, excitation, model, fit)
    a, d, tg, st = (ser[k] for k in ('amplitude', 'duration', 'target', 'stop'))
    h = 1e-3
    per: dict = {}
    for kind in INTERNAL_MODELS:
        m = replace(model, internal_model=kind)
        # the series holds the beliefs and errors of the model's own family already
        y, z = ((ser['y'], ser['z']) if kind == model.internal_model
                else L.log_gains(a, d, tg, st, m))
        y_up, _ = L.log_gains(a, d * math.exp(h), tg, p=m)
        y_dn, _ = L.log_gains(a, d * math.exp(-h), tg, p=m)
        per[kind] = (y, z - y, np.abs((y_up - y_dn) / (2 * h)))
    ok = np.logical_and.reduce([np.isfinite(y) & np.isfinite(j) & (j > 0)
                                for y, _, j in per.values()])
    out: dict = {'subject': sd.subject, 'group': sd.group, 'trials_used': int(ok.sum()),
                 'log_likelihood': {}, 'fits': {}}
    for kind, (y, e, jac) in per.items():
        yk = np.where(ok, y, np.nan)
        f = L.fit_two_rate(yk, e, fit)
        n = int(ok.sum())
        rss = float(np.nansum((f.yhat - yk) ** 2))
        ll = -0.5 * n * (math.log(2 * math.pi * rss / n) + 1.0) + float(np.sum(np.log(jac[ok])))
        out['log_likelihood'][kind] = ll
        out['fits'][kind] = {k: f.values[k] for k in ('gain_prior', 'tau_fast', 'tau_slow',
                                                      'b_fast', 'b_slow')}
        out['fits'][kind]['motor_noise_log_gain_sd'] = f.sigma
    ll = out['log_likelihood']
    out['log_lr_h1_h0'] = ll['muscle'] - ll['naive']
    return out


def _ratios(sessions, progress=None, what='', **kw) -> list:
    rows = []
    for i, sd in enumerate(sessions):
        if progress is not None:
            progress(i, len(sessions), f'{what}{sd.label}')
        try:
            rows.append(hypothesis_likelihoods(sd, **kw))
        except ValueError as exc:
            rows.append({'subject': sd.subject, 'group': sd.group, 'problem': str(exc)})
    return rows


def ratios_by_group(rows) -> dict:
    """{group: [log-likelihood ratio H1/H0]} of :func:`hypothesis_likelihoods`' answers."""
    out: dict = {}
    for r in rows:
        if 'log_lr_h1_h0' in r:
            out.setdefault(r['group'], []).append(r['log_lr_h1_h0'])
    return out


def reference_ratios(references: dict, progress=None, **kw) -> dict:
    """{hypothesis: {group: [log-likelihood ratio H1/H0 per session]}} of reference sessions
    (``{'h0': [SessionData], 'h1': [...]}``), for :func:`compare_hypotheses`."""
    return {h: ratios_by_group(_ratios(sds, progress, f'{h} reference ', **kw))
            for h, sds in references.items()}


def classify_ratios(lr, reference: dict, group: str) -> dict:
    """A group's per-session log-likelihood ratios ``lr`` against the reference's of the
    same ``group`` under each hypothesis (see :func:`compare_hypotheses`)."""
    from nms_nodes.analysis.virtual_limb import ttest_1samp
    n, mean = len(lr), float(np.mean(lr))
    res: dict = {'sessions': n, 'mean_log_lr_h1_h0': mean,
                 'sum_log_lr_h1_h0': float(np.sum(lr)),
                 'sessions_favouring_h1': int(np.sum(np.asarray(lr) > 0)),
                 't_test_against_0': ttest_1samp(lr), 'reference': {}}
    refs = {h: np.asarray(by.get(group, []), float) for h, by in reference.items()}
    refs = {h: r for h, r in refs.items() if r.size >= 2}
    ll = {}
    if len(refs) == 2:
        # one sd pooled over both references: a few sessions estimate each one's poorly, and
        # a narrow distribution beside a broad one would win at the broad one's own centre
        dof = sum(r.size - 1 for r in refs.values())
        sd = math.sqrt(sum(float(np.sum((r - r.mean()) ** 2)) for r in refs.values()) / dof)
        for h, r in refs.items():
            # the group's mean and the reference's mean are both estimates
            se = sd * math.sqrt(1.0 / n + 1.0 / r.size)
            res['reference'][h] = {'sessions': int(r.size), 'mean': float(r.mean()),
                                   'sd': float(np.std(r, ddof=1))}
            ll[h] = -0.5 * ((mean - float(r.mean())) / se) ** 2 - math.log(se)
        res['pooled_sd'] = sd
    if len(ll) == 2:
        res['log_bayes_factor_h1_h0'] = ll['h1'] - ll['h0']
        res['verdict'] = 'h1' if ll['h1'] > ll['h0'] else 'h0'
    else:
        res['problem'] = (f'needs 2 or more reference sessions of the {group} group under '
                          'each hypothesis')
    return res


def compare_hypotheses(sessions, reference: dict, progress=None, **kw) -> dict:
    """Which hypothesis (H0: the naive internal model, H1: a muscle prior) each group's
    sessions support, calibrated on reference sessions of each (model subjects of either
    hypothesis, both groups: ``reference`` is :func:`reference_ratios`' answer).

    The log-likelihood ratio H1/H0 of a session (:func:`hypothesis_likelihoods`) is not
    centred on 0 under either hypothesis: each family also reads the plant's physics (the
    muscle family explains a muscle's bursts better, and the naive one a force
    generator's, whatever the subject believed). So the group's mean ratio is set against
    its distribution under each hypothesis, from the reference sessions of the same group:
    Gaussian about each reference's mean, with the two references' pooled sd (over sqrt(n)
    for a mean of n sessions: the sessions are independent). The
    verdict is the hypothesis under which the group's mean is likelier; the log of their
    ratio (a log Bayes factor with equal priors) says by how much."""
    from nms_nodes.science.limb.internal import NAIVE
    rows = _ratios(sessions, progress, **kw)
    groups = {g: classify_ratios(lr, reference, g) for g, lr in ratios_by_group(rows).items()}
    return {'method': 'per session: the two-rate fit under each internal-model family ('
            f"{NAIVE}: H0, muscle: H1) and the log-likelihood of the bursts' log durations "
            "(the belief's Gaussian likelihood and the Jacobian of the family's inverse); "
            'per group: the mean log-likelihood ratio H1/H0 against its distribution under '
            'each hypothesis in reference sessions of that group (Gaussian), the likelier '
            'hypothesis named', 'sessions': rows, 'groups': groups}


METHOD = ('per completed trial: the rectangular burst whose response through the B2 filter '
          'best matches the excitation over the primary movement (release to stop, or to '
          'the activation minimum before a detected correction); y = ln of the gain with '
          "which the internal model (SPEC B1's limb) ends that burst on the target, "
          'z = ... where the primary movement ended (the re-simulated stop where corrected), '
          'e = z - y; two-rate model y_n = ln g0 + b_f F_n(a_f) + b_s F_n(a_s), '
          'F_n(a) = sum_k<n a^(n-1-k) e_k, least squares (= maximum likelihood, Gaussian '
          'motor noise) with the retentions profiled on a grid, then refined; vigor '
          'ln A_n = ln(A_final + (A_start - A_final) exp(-n / n_A)); 95 % intervals: '
          'profile likelihood (two-rate), +- 1.96 Fisher standard errors (vigor); a '
          "parameter whose interval spans more than a factor 3 (its time constant's for a "
          'retention) is undetermined, and so is the fast/slow split when a one-state '
          'model has an AIC as good')


def fit_sessions(sessions, progress=None, **kw) -> dict:
    """Every session's fit; JSON-ready (``series`` as lists). ``progress(i, n, label)``
    before each session, if given (a session takes a few seconds)."""
    out = []
    for i, sd in enumerate(sessions):
        if progress is not None:
            progress(i, len(sessions), sd.label)
        r = fit_session(sd, **kw)
        if 'two_rate' in r:
            r['two_rate'] = r['two_rate'].as_dict() | {
                'fitted_y': r['two_rate'].yhat.tolist()}
        if 'vigor' in r:
            r['vigor'] = {**r['vigor'], 'fitted': r['vigor']['fitted'].tolist()}
        r['series'] = {k: v.tolist() for k, v in r['series'].items()}
        out.append(r)
    return {'method': METHOD, 'intervals': 'profile likelihood (two-rate parameters), '
            'Fisher information (vigor; and every se)', 'sessions': out}


def learning_figures(res: dict, out: Path) -> list:
    """One figure per session: the belief (gain) and the amplitude over trials, data and
    fitted model."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    pngs = []
    for r in res['sessions']:
        ser = r['series']
        n = np.asarray(ser['practice'])
        fig, axs = plt.subplots(1, 2, figsize=(7.2, 2.6))
        sw = np.asarray(ser['kind']) == 'switch'
        axs[0].plot(n, np.exp(ser['y']), '.', ms=3, color='0.5', label='belief (data)')
        axs[0].plot(n[sw], np.exp(np.asarray(ser['y'], float)[sw]), 'x', ms=4, color='k',
                    label='switch trials')
        if 'two_rate' in r:
            axs[0].plot(n, np.exp(r['two_rate']['fitted_y']), '-', lw=1.2, color='#c0392b',
                        label='two-rate fit')
        axs[0].set_xlabel('trial')
        axs[0].set_ylabel('believed gain (Nm per unit excitation)', fontsize=7)
        axs[0].legend(fontsize=6)
        axs[1].plot(n, ser['amplitude'], '.', ms=3, color='0.5', label='burst amplitude')
        if 'vigor' in r:
            ok = np.isfinite(np.asarray(ser['amplitude'], float)) \
                & (np.asarray(ser['amplitude'], float) > 0)
            axs[1].plot(n[ok], r['vigor']['fitted'], '-', lw=1.2, color='#2c5aa0',
                        label='vigor fit')
        axs[1].set_xlabel('trial')
        axs[1].set_ylabel('amplitude (1)')
        axs[1].legend(fontsize=6)
        fig.suptitle(f'Learning model, {r["subject"]} ({r["group"]})', fontsize=9)
        fig.tight_layout()
        p = out / f'learning_model_{r["group"]}_{r["subject"]}.png'
        fig.savefig(p)
        plt.close(fig)
        pngs.append(p)
    return pngs


#: what the printout shows per session: (key, label, format)
_SHOWN = (('gain_prior', 'g0 (Nm/unit)', '{:.3g}'), ('a_fast', 'a_f', '{:.3f}'),
          ('b_fast', 'b_f', '{:.3f}'), ('a_slow', 'a_s', '{:.4f}'), ('b_slow', 'b_s', '{:.3f}'),
          ('tau_fast', 'tau_f (trials)', '{:.3g}'), ('tau_slow', 'tau_s (trials)', '{:.3g}'))
_SHOWN_VIGOR = (('amp_start', 'A_start', '{:.3f}'), ('amp_final', 'A_final', '{:.3f}'),
                ('amp_trials', 'n_A (trials)', '{:.3g}'), ('amp_cv', 'A cv', '{:.3f}'))


def _cell(f: dict, key: str, fmt: str, interval: bool = True) -> str:
    v = f['values'][key]
    if interval and key in f.get('interval_95', {}):
        lo, hi = f['interval_95'][key]
        text = f'{fmt.format(v)} [{fmt.format(lo)}, {fmt.format(hi)}]'
    else:
        text = f'{fmt.format(v)} +- {fmt.format(f["se"][key])}'
    return text + (' (undetermined)' if key in f['undetermined'] else '')


def learning_table(res: dict) -> tuple:
    """(title, header, rows) for the report: each session's estimates and intervals."""
    head = ['subject', 'group'] + [lab for _, lab, _ in _SHOWN] \
        + ['motor noise (ln gain sd)'] + [lab for _, lab, _ in _SHOWN_VIGOR]
    rows = []
    for r in res['sessions']:
        row = [r['subject'], r['group']]
        f = r.get('two_rate')
        row += ([_cell(f, k, fmt) for k, _, fmt in _SHOWN]
                + [f'{f["motor_noise_log_gain_sd"]:.3f}'] if f
                else [r.get('two_rate_problem', '')] + [''] * len(_SHOWN))
        v = r.get('vigor')
        row += ([_cell(v, k, fmt, interval=False) for k, _, fmt in _SHOWN_VIGOR] if v
                else [r.get('vigor_problem', '')] + [''] * (len(_SHOWN_VIGOR) - 1))
        rows.append(row)
    return ('Learning model (SPEC B6) per session: estimate [95 % profile-likelihood '
            'interval] or +- s.e. (Fisher information)', head, rows)


def learning_lines(res: dict) -> list:
    """A few terminal lines per session: the estimates and what is undetermined, and why."""
    lines = []
    for r in res['sessions']:
        who = f'learning model, {r["subject"]} ({r["group"]})'
        f = r.get('two_rate')
        if f is None:
            lines.append(f'{who}: {r.get("two_rate_problem")}')
            continue
        vals = ', '.join(f'{lab} {_cell(f, k, fmt)}' for k, lab, fmt in _SHOWN
                         if not k.startswith('a_'))
        lines.append(f'{who}: {vals}; motor noise {f["motor_noise_log_gain_sd"]:.3f} '
                     f'(ln gain sd), {f["trials_used"]} trials')
        for k, why in f['undetermined'].items():
            lines.append(f'  {k} undetermined: {why}')
        v = r.get('vigor')
        if v is not None:
            lines.append('  vigor: ' + ', '.join(f'{lab} {_cell(v, k, fmt, False)}'
                                                 for k, lab, fmt in _SHOWN_VIGOR))
            for k, why in v['undetermined'].items():
                lines.append(f'  {k} undetermined: {why}')
        else:
            lines.append(f'  vigor: {r.get("vigor_problem")}')
    return lines


def hypothesis_lines(res: dict | None) -> list:
    """Terminal lines of the hypothesis test (none without one)."""
    if not res:
        return []
    out = []
    for g, r in res['groups'].items():
        refs = ', '.join(f'{h.upper()} {v["mean"]:+.2f} +- {v["sd"]:.2f} ({v["sessions"]})'
                         for h, v in r['reference'].items())
        head = (f'hypotheses, {g} group ({r["sessions"]} sessions): mean log-likelihood ratio '
                f'H1/H0 {r["mean_log_lr_h1_h0"]:+.2f} per session; references {refs}')
        if 'verdict' in r:
            out.append(f'{head} -> {r["verdict"].upper()} (log Bayes factor H1/H0 '
                       f'{r["log_bayes_factor_h1_h0"]:+.1f})')
        else:
            out.append(f'{head}: {r["problem"]}')
    return out
