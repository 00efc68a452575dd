"""``nms identify roll-tracking``: bags -> describing functions -> model fit -> results.

Reads the runs of one configuration (or several, grouped by configuration), takes the
measurement window from each run's manifest, estimates H_e and H_x (SPEC A6 step 2), fits
the model (step 3), checks closed-loop stability and writes ``results.json``; optionally a
Table-5-style CSV and a report (Bode plots as PNG, summary as Markdown and HTML).
"""

from __future__ import annotations

import csv
import html
import json
import os
from pathlib import Path
import time

import numpy as np

from nms_nodes import __version__
from nms_nodes.bag import find_bags, manifest, signals
from nms_nodes.errors import BagError
from nms_nodes.node_params import i1_signal, i2_signal
from nms_nodes.science import params as P
from nms_nodes.science.closed_form import H_e_H_x
from nms_nodes.science.cramer_rao import bound, bound_error
from nms_nodes.science.describing import estimate, stick_responses
from nms_nodes.science.identification import (FREE_DEFAULT, fit, fit_responses, fit_warnings,
                                             IdentificationError, with_values)
from nms_nodes.science.stability import closed_loop

SIGNALS = ('e', 'x_s', 'm_s', 'i_1', 'i_2')
CRITERIA = {
    'spec': "SPEC A6 J over the describing functions (each weighted by its variance)",
    'ml': 'maximum likelihood: the x_s responses to i_1 and i_2, each weighted by its '
          'variance (run scatter pooled with the neighbouring non-excited bins)',
}


def _config_key(m: dict) -> str:
    c = m['config']
    return json.dumps({'subject': c['subject'], 'stick': c['experiment']['stick'],
                       'nodes': {n: c['node_parameters'][n] for n in
                                 ('stick_servo', 'pilot_display')}}, sort_keys=True)


def load_runs(bags: list[Path]) -> dict[str, list[tuple[Path, dict, dict]]]:
    """Group runs by configuration: {key: [(bag, manifest, window signals)]}.

    Manifests are checked first (a bad run fails before any bag is read); the bags are then
    read in parallel processes: reading is Python-bound and dominates the analysis time.
    """
    mans = []
    for bag in bags:
        m = manifest(bag)
        if m is None:
            raise BagError(f'{bag}: no manifest.json (not recorded by nms?)')
        if m.get('experiment') != 'roll_tracking':
            raise IdentificationError(f'{bag}: experiment {m.get("experiment")!r} is not '
                                      f'roll_tracking')
        if m.get('aborted'):
            raise IdentificationError(f'{bag}: run was aborted ({m["aborted"]})')
        mans.append(m)
    if len(bags) > 1:
        from concurrent.futures import ProcessPoolExecutor
        with ProcessPoolExecutor(min(len(bags), os.cpu_count() or 1)) as ex:
            windows = list(ex.map(_window, bags, mans))
    else:
        windows = [_window(bags[0], mans[0])] if bags else []
    groups: dict[str, list] = {}
    for bag, m, win in zip(bags, mans, windows):
        groups.setdefault(_config_key(m), []).append((bag, m, win))
    return groups


def _window(bag: Path, m: dict) -> dict:
    npar = m['config']['node_parameters']
    sp, pp = npar['stick_servo'], npar['pilot_display']
    if not sp['i1_enabled'] or not pp['i2_enabled']:
        raise IdentificationError(f'{bag}: both disturbances must be on (no excitation)')
    rate = m['rate_hz']
    win = sp['i1_window_s']
    if pp['i2_window_s'] != win:
        raise IdentificationError(f'{bag}: i_1 and i_2 have different windows')
    n0 = int(round(m['measurement']['start_s'] * rate))
    n = int(round(win * rate))
    if m['measurement']['duration_s'] + 1e-9 < win:
        raise IdentificationError(
            f'{bag}: measurement of {m["measurement"]["duration_s"]:g} s is too short: one '
            f'period of the disturbances is {win:g} s')
    sig = signals(bag, SIGNALS + ('t',))  # only the topics the analysis needs
    if len(sig['t']) < n0 + n:
        raise IdentificationError(f'{bag}: recording ends before the measurement window')
    out = {k: sig[k][n0:n0 + n] for k in SIGNALS}
    for name in ('i_1', 'i_2'):
        if not np.any(out[name]):
            raise IdentificationError(f'{bag}: {name} is zero (no excitation)')
    return out


def _subject_for(m: dict, subject_file: str | None) -> tuple[P.Subject, dict]:
    """Fixed values: a given subject file, else the subject the runs were made with."""
    from nms_nodes.config import load_subject
    if subject_file:
        subj, values, _ = load_subject(subject_file, m['config']['experiment']['stick'])
        return subj, values
    values = m['config']['subject']
    return P.subject_from_values('recorded', values), values


def _stick_for(m: dict) -> P.StickParams:
    from nms_nodes.node_params import stick_params
    return stick_params(m['config']['node_parameters']['stick_servo'])


def identify(runs: list, *, free=FREE_DEFAULT, subject_file: str | None = None,
             bias_correction: bool = True, variance: str = 'auto', detrend: int = 3,
             criterion: str = 'spec') -> dict:
    """Identify one configuration; returns the results dictionary (JSON-ready).

    criterion: 'spec' (SPEC A6's J over the describing functions) or 'ml' (the likelihood of
    the stick responses, which reaches the Cramer-Rao bound; see ``fit_responses``). The
    describing functions are estimated and reported either way.
    """
    if criterion not in CRITERIA:
        raise IdentificationError(f'criterion must be one of {", ".join(CRITERIA)}, got '
                                  f'{criterion!r}')
    t0 = time.monotonic()
    m0 = runs[0][1]
    npar = m0['config']['node_parameters']
    i1, i2 = i1_signal(npar['stick_servo']), i2_signal(npar['pilot_display'])
    window = npar['stick_servo']['i1_window_s']
    if variance == 'auto':
        # run scatter needs enough runs to be a usable weight; below that pool it with the
        # remnant seen at the non-excited bins
        variance = 'runs' if len(runs) >= 6 else 'pooled'
    df = estimate([r[2] for r in runs], i1.k, i2.k, window, variance=variance,
                  detrend=detrend)
    subject, fixed = _subject_for(m0, subject_file)
    stick = _stick_for(m0)
    if len(runs) < 2 and variance == 'runs':
        raise IdentificationError('need at least 2 runs for run-to-run variance (or use '
                                  '--variance noise)')
    sr = None
    if criterion == 'ml':
        if len(runs) < 2:
            raise IdentificationError('criterion ml needs at least 2 runs')
        sr = stick_responses([r[2] for r in runs], i1.k, i2.k, window, detrend=detrend)
        res = fit_responses(sr, subject, stick, free=free)
    else:
        res = fit(df, subject, stick, free=free, bias_correction=bias_correction)
    if not res.converged:
        raise IdentificationError(f'fit did not converge: {res.message}')
    if not np.all(np.isfinite(res.sd)):
        raise IdentificationError('fit is not identifiable (infinite standard deviation)')
    truth = m0['config']['subject'] if subject_file is None else None
    true_stab, cr, cr_fit = None, None, None
    if truth is not None:
        true_subject = P.subject_from_values('true', truth)
        true_stab = closed_loop(true_subject, stick).as_dict()
        if bound_error(true_subject) is None and true_stab['stable']:
            cr = bound(true_subject, stick, i1, i2, len(runs), free=res.names).cr
            if res.stability.stable:  # the Fisher sd is taken there: compare like with like
                at_fit = with_values(true_subject, dict(zip(res.names, res.values)))
                cr_fit = bound(at_fit, stick, i1, i2, len(runs), free=res.names).cr
    def cplx(h, v):
        return [{'re': float(a.real), 'im': float(a.imag), 'var': float(b)}
                for a, b in zip(h, v)]
    params = {}
    for i, name in enumerate(res.names):
        params[name] = {'value': float(res.values[i]), 'sd': float(res.sd[i])}
        if truth is not None:
            params[name]['true'] = float(truth[name])
        if cr is not None:  # what any unbiased estimator could do with these runs
            params[name]['cramer_rao_sd'] = float(cr[i])
        if cr_fit is not None:  # the same at the estimate, where the reported sd is taken
            params[name]['cramer_rao_sd_at_estimate'] = float(cr_fit[i])
    extra = {}
    if sr is not None:
        extra['stick_responses'] = {
            'i_1': cplx(sr.y1, sr.var1), 'i_2': cplx(sr.y2, sr.var2),
            'model': {'i_1': cplx(res.model[0], np.zeros(len(sr.y1))),
                      'i_2': cplx(res.model[1], np.zeros(len(sr.y2)))}}
    return {
        'format': 'nms-identification/1', 'software': __version__,
        'analysis': 'roll_tracking', 'bags': [str(r[0]) for r in runs], 'n_runs': len(runs),
        'configuration': {'subject_file': m0['config']['subject_file'],
                          'stick': m0['config']['experiment']['stick'],
                          'fixed': {k: v for k, v in fixed.items() if k not in res.names}},
        'method': {'free': list(res.names), 'bias_correction': bias_correction,
                   'variance': variance, 'detrend_order': detrend,
                   'criterion': criterion, 'criterion_text': CRITERIA[criterion]},
        'frequencies_rad_s': {'i_1': df.w1.tolist(), 'i_2': df.w2.tolist()},
        'H_e': {'i_1': cplx(df.H_e1, df.var_e1), 'i_2': cplx(df.H_e2, df.var_e2)},
        'H_x': {'i_1': cplx(df.H_x1, df.var_x1), 'i_2': cplx(df.H_x2, df.var_x2)},
        'parameters': params,
        'correlation': {'names': list(res.names), 'matrix': res.corr.tolist()},
        'warnings': fit_warnings(res) + _below_bound(res, cr_fit, criterion),
        'J': res.J, 'n_residuals': res.n_residuals, 'iterations': res.iterations,
        'stability': res.stability.as_dict(),
        'true_stability': true_stab,
        **extra,
        'wall_s': time.monotonic() - t0,
    }


def _below_bound(res, cr, criterion) -> list:
    """A reported sd under the Cramer-Rao bound at the fitted values (known for model
    subjects: the remnant's intensity is recorded) is wrong."""
    if cr is None:
        return []
    why = ("SPEC's J counts 60 correlated estimates as independent; --criterion ml gives an "
           'sd that holds' if criterion == 'spec' else 'the variance estimate is low')
    return [f'{n}: the reported sd {sd:.3g} is below the Cramer-Rao bound {c:.3g} at the '
            f'fitted values for these runs, so it is too small ({why})'
            for n, sd, c in zip(res.names, res.sd, cr) if sd < 0.9 * c]


def label(result: dict) -> str:
    name = Path(result['configuration']['subject_file']).stem.split('_stick')[0]
    return f'{name} st{result["configuration"]["stick"]}'


def write_table(results: list[dict], path: Path) -> None:
    """Table-5-style CSV: rows are parameters, columns subject x stick ('value (sd)')."""
    names = []
    for r in results:
        names += [n for n in r['parameters'] if n not in names]
    with open(path, 'w', newline='') as f:
        w = csv.writer(f)
        w.writerow(['param'] + [label(r) for r in results])
        for n in names:
            w.writerow([n] + [f'{r["parameters"][n]["value"]:.4g} ({r["parameters"][n]["sd"]:.2g})'
                              if n in r['parameters'] else '' for r in results])
        w.writerow(['J'] + [f'{r["J"]:.1f}' for r in results])
        w.writerow(['stable'] + [str(r['stability']['stable']).lower() for r in results])


def write_report(result: dict, out: Path) -> list[Path]:
    """Bode plots of H_e and H_x (estimates +-1 sd, fitted model) and a summary."""
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    # rebuild the fitted model on a dense grid
    m = manifest(Path(result['bags'][0]))
    subject, _ = _subject_for(m, None)
    fitted = with_values(subject, {k: v['value'] for k, v in result['parameters'].items()})
    stick = _stick_for(m)
    wd = np.logspace(np.log10(0.3), np.log10(60.0), 300)
    he, hx = H_e_H_x(wd, fitted.arm, fitted.controller, fitted.pilot, stick)
    true = None
    if all('true' in p for p in result['parameters'].values()):
        ts = with_values(subject, {k: v['true'] for k, v in result['parameters'].items()})
        true = H_e_H_x(wd, ts.arm, ts.controller, ts.pilot, stick)
    fig, ax = plt.subplots(2, 2, figsize=(10, 7), sharex=True)
    for col, (name, model) in enumerate((('H_e', he), ('H_x', hx))):
        ax[0, col].loglog(wd, np.abs(model), 'k-', lw=1.2, label='fitted model')
        ax[1, col].semilogx(wd, np.degrees(np.unwrap(np.angle(model))), 'k-', lw=1.2)
        if true is not None:
            ax[0, col].loglog(wd, np.abs(true[col]), 'g--', lw=1.0, label='true (model subject)')
            ax[1, col].semilogx(wd, np.degrees(np.unwrap(np.angle(true[col]))), 'g--', lw=1.0)
        for key, mk, lab in (('i_1', 'o', 'via i_1 (stick)'), ('i_2', 's', 'via i_2 (roll)')):
            w = np.array(result['frequencies_rad_s'][key])
            h = np.array([p['re'] + 1j * p['im'] for p in result[name][key]])
            sd = np.sqrt([p['var'] for p in result[name][key]])
            ax[0, col].errorbar(w, np.abs(h), yerr=sd, fmt=mk, ms=4, mfc='none', capsize=2,
                                label=lab)
            ph = np.degrees(np.angle(h))
            ref = np.degrees(np.unwrap(np.angle(np.interp(w, wd, model.real)
                                                + 1j * np.interp(w, wd, model.imag))))
            ph = ph + 360.0 * np.round((ref - ph) / 360.0)
            ax[1, col].errorbar(w, ph, yerr=np.degrees(sd / np.maximum(np.abs(h), 1e-12)),
                                fmt=mk, ms=4, mfc='none', capsize=2)
        unit = 'Nm/rad'
        ax[0, col].set_title(f'{name}  (m_s = H_e e + H_x x_s)')
        ax[0, col].set_ylabel(f'|{name}| ({unit})')
        ax[1, col].set_ylabel('phase (deg)')
        ax[1, col].set_xlabel('frequency (rad/s)')
        for a in ax[:, col]:
            a.grid(True, which='both', alpha=0.3)
    ax[0, 0].legend(fontsize=8)
    fig.suptitle(f'{label(result)}: {result["n_runs"]} runs, criterion '
                 f'{result["method"]["criterion"]}, J = {result["J"]:.1f}')
    fig.tight_layout()
    png = out / 'bode.png'
    fig.savefig(png, dpi=120)
    plt.close(fig)
    rows = []
    for n, p in result['parameters'].items():
        true = p.get('true')
        rows.append((n, f'{p["value"]:.4g}', f'{p["sd"]:.2g}',
                     '' if true is None else f'{true:.4g}',
                     '' if true is None else f'{(p["value"] - true) / p["sd"]:+.2f}',
                     f'{p["cramer_rao_sd"]:.2g}' if 'cramer_rao_sd' in p else ''))
    st = result['stability']
    md = [f'# Roll-tracking identification: {label(result)}', '',
          f'{result["n_runs"]} runs; free parameters {", ".join(result["method"]["free"])}; '
          f'criterion {result["method"]["criterion"]} ({result["method"]["criterion_text"]}); '
          f'J = {result["J"]:.1f} over {result["n_residuals"]} residuals.', '',
          '| parameter | estimate | sd | true | (est - true)/sd | Cramer-Rao sd |',
          '|---|---|---|---|---|---|']
    md += [f'| {" | ".join(r)} |' for r in rows]
    verdict = 'stable' if st['stable'] else 'UNSTABLE'
    md += ['', f'Closed loop with the fitted values: **{verdict}**'
           f' (largest real part of the roots {st["max_real_part"]:.3f} 1/s).', '']
    md += [f'- Warning: {w}' for w in result.get('warnings', [])]
    md += ['', '![Bode plots](bode.png)', '']
    (out / 'summary.md').write_text('\n'.join(md))
    tr = ''.join('<tr>' + ''.join(f'<td>{html.escape(c)}</td>' for c in r) + '</tr>'
                 for r in rows)
    (out / 'summary.html').write_text(
        f'<!doctype html><meta charset="utf-8"><title>{html.escape(label(result))}</title>'
        f'<h1>Roll-tracking identification: {html.escape(label(result))}</h1>'
        f'<p>{result["n_runs"]} runs, J = {result["J"]:.1f}; closed loop '
        f'{"stable" if st["stable"] else "UNSTABLE"}.</p><table border="1" cellpadding="4">'
        f'<tr><th>parameter</th><th>estimate</th><th>sd</th><th>true</th>'
        f'<th>(est-true)/sd</th><th>Cramer-Rao sd</th></tr>{tr}</table>'
        f'<p><img src="bode.png" width="900"></p>')
    return [png, out / 'summary.md', out / 'summary.html']


def run_identify(paths, out: Path, *, report: Path | None = None, table: Path | None = None,
                 free=FREE_DEFAULT, subject_file=None, bias_correction=True,
                 variance='auto', criterion='spec', echo=print) -> list[dict]:
    groups = load_runs(find_bags(paths))
    results = []
    for runs in groups.values():
        res = identify(runs, free=free, subject_file=subject_file,
                       bias_correction=bias_correction, variance=variance,
                       criterion=criterion)
        results.append(res)
        echo(summary_text(res))
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    with open(out, 'w') as f:
        json.dump(results[0] if len(results) == 1 else results, f, indent=1)
    if table:
        write_table(results, Path(table))
    if report:
        for res in results:
            sub = Path(report)
            if len(results) > 1:
                sub = sub / label(res).replace(' ', '_')
            write_report(res, sub)
    return results


def summary_text(res: dict) -> str:
    crit = res.get('method', {}).get('criterion', 'spec')
    lines = [f'{label(res)}: {res["n_runs"]} runs, criterion {crit}, J = {res["J"]:.1f}, '
             f'closed loop {"stable" if res["stability"]["stable"] else "UNSTABLE"}']
    has_cr = any('cramer_rao_sd' in p for p in res['parameters'].values())
    lines.append(f'  {"param":8s} {"estimate":>10s} {"sd":>9s} {"true":>9s} {"z":>6s}'
                 + (f' {"CR sd":>9s}' if has_cr else ''))
    for n, p in res['parameters'].items():
        t = p.get('true')
        lines.append(f'  {n:8s} {p["value"]:10.4f} {p["sd"]:9.4f} '
                     + (f'{t:9.4f} {(p["value"] - t) / p["sd"]:+6.2f}' if t is not None else '')
                     + (f' {p["cramer_rao_sd"]:9.4f}' if 'cramer_rao_sd' in p else ''))
    if has_cr:
        lines.append('  CR sd: the Cramer-Rao bound at the true values for these runs (the '
                     'least sd any unbiased estimator can have)')
    lines += [f'  warning: {w}' for w in res.get('warnings', [])]
    return '\n'.join(lines)
