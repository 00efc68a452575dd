"""``nms``: the user CLI (experiments, bags, identification, e-stop).

Errors: one line on stderr; exit code 2 for invalid input (nothing was run), 1 for a run that
failed (its bag is closed and its reason recorded)."""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import sys

__all__ = ['build_parser', 'entry', 'main']


def _experiment(args) -> int:
    from nms_nodes.config import config_dir, describe_keys
    from nms_nodes.errors import ConfigError
    if args.help_config:
        print(describe_keys())
        return 0
    if not args.out:
        raise ConfigError('experiment: --out DIR is required (the run directory)')
    from nms_nodes.orchestrator import run_experiment
    path = args.file
    if path is None:
        path = config_dir() / 'experiments' / 'roll_tracking.yaml'
    progress = 'none' if args.quiet else args.progress
    echo = (lambda *a, **k: None) if args.quiet else print
    bags = run_experiment(path, Path(args.out), args.set, echo=echo, progress=progress)
    print(f'{len(bags)} run(s) recorded in {args.out}: ' + ', '.join(b.name for b in bags))
    return 0


def _config_check(args) -> int:
    from nms_nodes.config import load_experiment, node_parameters
    exp = load_experiment(args.file, args.set)  # everything an experiment validates
    node_parameters(exp)
    from nms_nodes.orchestrator.manifest import run_summary
    print(f'{args.file}: valid ({run_summary(exp)})')
    if exp.values['experiment'] == 'roll_tracking' and not exp.values['person']:
        from nms_nodes.design import identifiability_problems
        for text in identifiability_problems(exp):
            print(f'warning: {text}')
    return 0


def _design(args) -> int:
    from nms_nodes.design import design_roll_tracking
    print(design_roll_tracking(args.file, args.set, free=args.free, target=args.target,
                               bandwidth=args.bandwidth, remnant_family=args.remnant_family))
    return 0


def _design_hardware(args) -> int:
    from nms_nodes.design_hardware import design_hardware
    print(design_hardware(args.file, args.set))
    return 0


def _identify_hardware(args) -> int:
    from nms_nodes.identify_hardware import run_identify as run_hw
    run_hw(args.bags, Path(args.out), report=Path(args.report) if args.report else None,
           table=Path(args.table) if args.table else None, jobs=args.jobs,
           progress=args.progress)
    print(f'wrote {args.out}' + (f', report in {args.report}' if args.report else ''))
    return 0


def _bag_export(args) -> int:
    from nms_nodes.bag import export
    out = export(Path(args.bag), Path(args.out))
    print(f'wrote {out}')
    return 0


def _bag_info(args) -> int:
    from nms_nodes.bag import info
    print(info(Path(args.bag)))
    return 0


def _identify(args) -> int:
    from nms_nodes.identify import run_identify
    free = tuple(args.free.split(',')) if args.free else None
    kw = {'free': free} if free else {}
    run_identify(args.bags, Path(args.out), report=Path(args.report) if args.report else None,
                 table=Path(args.table) if args.table else None, subject_file=args.subject,
                 bias_correction=not args.no_bias_correction, variance=args.variance,
                 criterion=args.criterion, bandwidth=args.bandwidth,
                 remnant_family=args.remnant_family,
                 hardware=Path(args.hardware) if args.hardware else None, **kw)
    print(f'wrote {args.out}' + (f', report in {args.report}' if args.report else ''))
    return 0


def _estop_domain(args) -> int:
    """--domain-id, else ROS_DOMAIN_ID, as every other command; with neither, no default:
    an e-stop sent to domain 0 would stop nothing of an experiment on another."""
    from nms_nodes.errors import ConfigError
    if args.domain_id is None:
        text = os.environ.get('ROS_DOMAIN_ID', '').strip()
        if not text:
            raise ConfigError("estop: no ROS domain: give --domain-id (printed when the "
                              "experiment's graph connects) or set ROS_DOMAIN_ID")
        if not text.isdigit():
            raise ConfigError(f'ROS_DOMAIN_ID={text!r}: not a ROS domain (0..232)')
        args.domain_id = int(text)
    if not 0 <= args.domain_id <= 232:
        raise ConfigError(f'--domain-id {args.domain_id}: not a ROS domain (0..232)')
    return args.domain_id


def _estop(args) -> int:
    _estop_domain(args)
    if args.watch:
        return _estop_watch(args)
    from nms_nodes.estop import send_estop
    res = send_estop(args.domain_id, args.reason, timeout=args.timeout)
    print(res.text(), file=sys.stdout if res.acks else sys.stderr)
    return 0 if res.acks else 1


def _estop_watch(args) -> int:
    """Hold the e-stop paths open; every Enter stops the stick (q or end of input leaves)."""
    from nms_nodes.estop import EstopClient
    client = EstopClient(args.domain_id)
    try:
        connected = client.wait_connected(args.timeout)
        print(f'watching ROS domain {args.domain_id} ('
              f'{"stick servo connected" if connected else "no stick servo seen yet"}): '
              f'press Enter to stop, q to quit', flush=True)
        for line in sys.stdin:
            if line.strip().lower() in ('q', 'quit'):
                break
            res = client.stop(line.strip() or args.reason)
            print(res.text(), flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        client.close()
    return 0


def _bag_repair(args) -> int:
    from nms_nodes.bag import repair
    out, n, note = repair(Path(args.bag), Path(args.out) if args.out else None)
    print(f'repaired {args.bag} -> {out}: {n} messages recovered; {note}')
    return 0


def _analyze(args) -> int:
    from nms_nodes.analysis.virtual_limb import run_analyze
    refs = {h: r for h, r in (('h0', args.reference_h0), ('h1', args.reference_h1)) if r}
    run_analyze(args.inputs, Path(args.out), Path(args.report) if args.report else None,
                fit_learning=args.fit_learning, hypotheses=refs or None)
    print(f'wrote {args.out}' + (f', report in {args.report}' if args.report else ''))
    return 0


def _study(args) -> int:
    from nms_nodes.study import run_study
    groups = ['muscle', 'force'] if args.group == 'both' else [args.group]
    run_study(Path(args.out), groups=groups, subjects=args.subjects, seed=args.seed,
              trials=args.trials, limb_subject=args.subject, jobs=args.jobs,
              scheduler=args.scheduler, progress=args.progress, analyse=not args.no_analysis,
              fit_learning=args.fit_learning, hypothesis=args.hypothesis or '')
    return 0


def _joystick_list(args) -> int:
    from nms_nodes.joystick import list_devices
    devs = list_devices()
    if not devs:
        print('no joystick connected (SDL sees none)')
        return 0
    for d in devs:
        print(f'{d["index"]}: {d["name"]!r}  guid {d["guid"]}  {d["axes"]} axes, '
              f'{d["buttons"]} buttons' + ('  (virtual)' if d.get('virtual') else ''))
    return 0


def _joystick_watch(args) -> int:
    import time
    from nms_nodes.joystick import AxisMap, open_device
    amap = AxisMap(axis=args.axis, gain=args.gain, dead_band=args.dead_band,
                   invert=args.invert)
    end = time.monotonic() + args.seconds if args.seconds > 0 else float('inf')
    with open_device(args.device, amap) as dev:
        print(f'{dev.index}: {dev.name!r}, axis {args.axis} (Ctrl-C ends)', flush=True)
        while time.monotonic() < end:
            raw, value, buttons = dev.read()
            print(f'raw {raw:+.4f}  value {value:+.4f}  buttons {buttons:#06x}', flush=True)
            time.sleep(0.05)
    return 0


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version('nms_nodes')
    except PackageNotFoundError:  # run from a source tree that was not installed
        return 'unknown (not installed)'


def _joystick_virtual(args) -> int:
    from nms_nodes.joystick_drive import run_virtual
    return run_virtual(args.port, axis=args.axis, signal=args.signal,
                       amplitude=args.amplitude, frequency_hz=args.frequency_hz,
                       seconds=args.seconds, step=args.step)


def _keys() -> str:
    from nms_nodes.config import EXPERIMENT_KEYS
    return ', '.join(k for k in EXPERIMENT_KEYS if k != 'nodes') + \
        ', nodes.<node>.<parameter>'


def _export_columns(which: str) -> str:
    import nms_msgs_py
    return ', '.join(c[0] for c in getattr(nms_msgs_py, which))


def _limb_columns() -> tuple:
    from nms_nodes.analysis.virtual_limb import SAMPLE_COLUMNS
    return SAMPLE_COLUMNS


def _add_estop(sub) -> None:
    s = sub.add_parser('estop', help='emergency stop: put the stick of a running experiment '
                       'into its safe state',
                       description="Emergency stop: the stick servo of the experiment on the "
                       'ROS domain given enters its safe state at once (a position hold, the '
                       "pilot's moment ignored), brakes to rest and the run ends with the "
                       "reason in its manifest. The request goes to the stick's local port "
                       '(same host, no discovery) and over /nms/estop; exit 0 once a stick '
                       'acknowledged, 1 if none answered.')
    s.add_argument('--domain-id', type=int, default=None, help="the experiment's "
                   'ROS_DOMAIN_ID (printed when the graph connects; default: ROS_DOMAIN_ID)')
    s.add_argument('--reason', default='experimenter',
                   help='why (recorded unchanged in the run manifest)')
    s.add_argument('--watch', action='store_true', help='stay connected; every Enter stops '
                   'the stick (about a millisecond: no start-up, no discovery); q quits')
    s.add_argument('--timeout', type=float, default=3.0, help='longest wait for a stick servo '
                   'over DDS when none answers on this host (s, default 3)')
    s.set_defaults(func=_estop)


def _estop_parser() -> argparse.ArgumentParser:
    """``nms estop`` alone: its start-up is part of the time to the safe state, so it does
    not build the other commands' parsers (whose help loads numpy and the config)."""
    p = argparse.ArgumentParser(prog='nms', description=__doc__.splitlines()[0])
    _add_estop(p.add_subparsers(dest='command', required=True))
    return p


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog='nms', description=__doc__.splitlines()[0])
    p.add_argument('--version', action='version', version=f'nms {_version()}')
    sub = p.add_subparsers(dest='command', required=True)
    e = sub.add_parser('experiment', help='run an experiment file through the node graph')
    e.add_argument('file', nargs='?', help='experiment YAML (default: the shipped '
                   'roll_tracking.yaml)')
    e.add_argument('--out', help='output directory (one bag per run); required to run')
    e.add_argument('--help-config', action='store_true', help='print every key of the '
                   'experiment file and every node parameter, with type, range and default')
    e.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                   help='override a key (repeatable), e.g. runs=2, stick=3, clock=realtime, '
                   'nodes.stick_servo.position_limit_deg=20. Keys: ' + _keys())
    e.add_argument('--progress', choices=('auto', 'bar', 'lines', 'none'), default='auto',
                   help='progress while a run goes: a bar on a terminal, lines otherwise '
                   '(auto)')
    e.add_argument('--quiet', action='store_true', help='print only the final line and errors')
    e.set_defaults(func=_experiment)
    c = sub.add_parser('config', help='experiment files')
    csub = c.add_subparsers(dest='config_command', required=True)
    cc = csub.add_parser('check', help='validate an experiment file (and --set overrides) '
                         'without running it; say what would make it unidentifiable')
    cc.add_argument('file', help='experiment YAML')
    cc.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='override a key as for nms experiment')
    cc.set_defaults(func=_config_check)
    g = sub.add_parser('design', help='how precise an identification can be, before running '
                       'it (Cramer-Rao bound)')
    gsub = g.add_subparsers(dest='analysis', required=True)
    gr = gsub.add_parser('roll-tracking', help='SPEC A6 experiment: the bound per parameter '
                         'and the runs needed')
    gr.add_argument('file', nargs='?', help='experiment YAML (default: the shipped '
                    'roll_tracking.yaml)')
    gr.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='override a key as for nms experiment, e.g. runs=16, '
                    'subject=subject4, measure_s=163.84. Keys: ' + _keys())
    gr.add_argument('--free', help='comma-separated free parameters '
                    '(default K_p,dt_p,K_n,tau_nI,K_f)')
    gr.add_argument('--bandwidth', type=float, default=20.0, metavar='RAD_S',
                    help='the all-bin bound (criterion whittle): top of the band of '
                    'remnant-only bins (default 20 rad/s)')
    gr.add_argument('--remnant-family', choices=('first-order', 'lowpass'),
                    default='first-order',
                    help='the all-bin bound: the remnant family estimated beside the loop '
                    '(as nms identify roll-tracking --remnant-family)')
    gr.add_argument('--target', default='15%',
                    help='relative precision asked for: a percentage (15%%) or a fraction '
                    '(0.15); default 15%%')
    gr.set_defaults(func=_design)
    gh = gsub.add_parser('hardware', help='SPEC A5 experiment: the bound of one test '
                         'recording, and whether K_e and K_c could be identified with it')
    gh.add_argument('file', nargs='?', help='experiment YAML (default: the shipped '
                    'hardware_perturbation.yaml)')
    gh.add_argument('--set', action='append', default=[], metavar='KEY=VALUE',
                    help='override a top-level key, e.g. subject=subject2, stick=3')
    gh.set_defaults(func=_design_hardware)
    d = sub.add_parser('identify', help='offline identification from recorded bags')
    dsub = d.add_subparsers(dest='analysis', required=True)
    rt = dsub.add_parser('roll-tracking', help='SPEC A6: describing functions and model fit',
                         description='Describing functions and the model fit of SPEC A6 from '
                         'the runs given (bags or experiment directories), per configuration '
                         'found; every whole period of the disturbances in a measurement is '
                         'used.')
    rt.add_argument('bags', nargs='+', metavar='BAG_OR_DIR')
    rt.add_argument('--out', required=True, help='results.json')
    rt.add_argument('--report', help='directory for Bode plots and a summary')
    rt.add_argument('--table', help='Table-5-style CSV over all configurations given')
    rt.add_argument('--free', help='comma-separated free parameters '
                    '(default K_p,dt_p,K_n,tau_nI,K_f)')
    rt.add_argument('--subject', help='subject YAML with the fixed (hardware) values; '
                    'default: the subject the runs were recorded with')
    rt.add_argument('--variance', choices=('auto', 'runs', 'noise', 'pooled'), default='auto',
                    help='variance of the estimates: run-to-run scatter, remnant at '
                    'non-excited bins, or both (auto: noise for noise-free runs, runs with '
                    '6+ runs x periods, else pooled)')
    rt.add_argument('--criterion', choices=('spec', 'ml', 'whittle'), default='spec',
                    help="fit criterion (default spec): SPEC A6's J over the describing "
                    'functions (spec), '
                    'the likelihood of the stick responses (ml: reaches the Cramer-Rao '
                    'bound, several times tighter for some parameters), or the likelihood '
                    'of x_s over every bin of the band, the remnant spectrum fitted too '
                    '(whittle: K_f, K_p and dt_p several times tighter again; checked '
                    'against ml)')
    rt.add_argument('--bandwidth', type=float, default=20.0, metavar='RAD_S',
                    help='whittle: top of the band of remnant-only bins (default 20 rad/s)')
    rt.add_argument('--remnant-family', choices=('first-order', 'lowpass'),
                    default='first-order',
                    help='whittle: the remnant spectrum fitted beside the loop: first-order '
                    "(SPEC A4's low-pass: std and corner; default) or lowpass (its roll-off "
                    'order fitted too: robust to a steeper remnant, less precise)')
    rt.add_argument('--no-bias-correction', action='store_true',
                    help='compare with the closed form itself, not as seen by the estimator')
    rt.add_argument('--hardware', metavar='HW_RESULTS.json',
                    help='results of nms identify hardware: the hardware identified for '
                    "the runs' subject (B_m, I_a, K_pec, B_c; K_e, K_c as fixed there) "
                    "instead of the subject file's")
    rt.set_defaults(func=_identify)
    hw = dsub.add_parser('hardware', help='SPEC A5: per-recording maximum likelihood of the '
                         'arm hardware, Table 2 per subject',
                         description='Filter-error maximum likelihood (Kalman filter) of '
                         'B_m, I_a, K_pec, B_c, K_q, tau_q per test recording of the '
                         'stick-perturbation sessions given (session directories or runs; a '
                         "session's calibration holds calibrate its EMG), K_e and K_c fixed; "
                         'per subject the mean, sigma, Cramer-Rao sd and n accepted. A run '
                         'that cannot be used is reported and skipped.')
    hw.add_argument('bags', nargs='+', metavar='BAG_OR_DIR')
    hw.add_argument('--out', required=True, help='results.json')
    hw.add_argument('--report', help='directory for the per-offset-force plot and a summary')
    hw.add_argument('--table', help='Table-2 CSV (one row per subject)')
    hw.add_argument('--jobs', type=int, default=None,
                    help='processes identifying in parallel (default: the CPU count)')
    hw.add_argument('--progress', choices=('auto', 'bar', 'lines', 'none'), default='auto',
                    help='a bar on a terminal (auto), lines, or none')
    hw.set_defaults(func=_identify_hardware)
    b = sub.add_parser('bag', help='inspect and export recorded bags')
    bsub = b.add_subparsers(dest='bag_command', required=True)
    x = bsub.add_parser('export', help='signals as .npz or .csv (SI units, one row per tick)',
                        description="Export a run's signals, one row per tick, SI units. "
                        'Roll tracking: ' + _export_columns('EXPORT_COLUMNS') + '. Stick '
                        'perturbation: ' + _export_columns('HW_EXPORT_COLUMNS') + ' (and, in '
                        'the .npz, the raw EMG emg_raw, emg_raw_t). Virtual limb: per frame '
                        + ', '.join(_limb_columns()) + ', and a per-trial table '
                        '(NAME_trials.csv; the .npz is the session file nms analyze reads). '
                        'The format follows --out: .npz (arrays by name, a units array) or '
                        '.csv (a header row, then numbers only; the units in NAME.units.json '
                        'beside it).')
    x.add_argument('bag', help='a run directory (runNN)')
    x.add_argument('--out', required=True, help='FILE.npz or FILE.csv')
    x.set_defaults(func=_bag_export)
    r = bsub.add_parser('repair', help='rewrite a bag whose recorder died (no metadata.yaml '
                        'or MCAP footer) from its complete chunks',
                        description='Rewrite a bag whose recorder died from its complete '
                        'chunks. The copy goes to DIR/repaired/NAME, where a scan of DIR for '
                        'runs does not count it twice: nms identify DIR uses it in place of '
                        'the dead DIR/NAME. A healthy bag is refused (nothing to repair).')
    r.add_argument('bag', help='the dead run directory (DIR/NAME)')
    r.add_argument('--out', help='the new bag directory (default DIR/repaired/NAME); must not '
                   'exist')
    r.set_defaults(func=_bag_repair)
    _add_estop(sub)
    i = bsub.add_parser('info', help='a run in the style of ros2 bag info: files, duration, '
                        'records per topic, loop quality or speed, how it ended')
    i.add_argument('bag', help='a run, or an experiment directory (lists its runs)')
    i.set_defaults(func=_bag_info)
    from nms_nodes.bag_play import add_play_command
    from nms_nodes.bag_record import add_record_command
    add_play_command(bsub)  # play and record: as ros2 bag's
    add_record_command(bsub)
    st = sub.add_parser('study', help='many model-subject sessions at once, then their '
                        'analysis')
    ssub = st.add_subparsers(dest='study', required=True)
    sv = ssub.add_parser('virtual-limb', help='Study B with model subjects: sessions in '
                         'parallel (or on a Dask cluster), one bag each, then nms analyze',
                         description='Runs --subjects model-subject sessions per group '
                         '(the virtual-limb graph cores in process, which the node '
                         'graph reproduces bit for bit), writes each as a bag in '
                         'OUT/<group>_sNN/run01, and analyses them into OUT/results.json and '
                         'OUT/report/.')
    sv.add_argument('--group', choices=('muscle', 'force', 'both'), default='both',
                    help='the group(s): muscle, force (the force generator) or both')
    sv.add_argument('--subjects', type=int, default=10, help='model subjects per group')
    sv.add_argument('--out', required=True, help='study directory (new)')
    sv.add_argument('--seed', type=int, default=1, help='base seed (subject s of group g: '
                    'seed + 1000 g + s)')
    sv.add_argument('--trials', type=int, default=0, help='scheduled trials per session '
                    '(0: all 276)')
    sv.add_argument('--subject', default=None, help='limb subject file (default '
                    'limb_subject1)')
    sv.add_argument('--jobs', type=int, default=None, help='processes (default: the CPUs)')
    sv.add_argument('--scheduler', default=None, metavar='ADDRESS', help='run the sessions '
                    'on this Dask distributed scheduler (tcp://host:8786) instead')
    sv.add_argument('--progress', choices=('auto', 'bar', 'lines', 'none'), default='auto')
    sv.add_argument('--no-analysis', action='store_true', help='only run the sessions')
    sv.add_argument('--fit-learning', action='store_true', help="the analysis also fits "
                    "SPEC B6's learning model to each session (nms analyze virtual-limb "
                    '--fit-learning)')
    sv.add_argument('--hypothesis', choices=('h0', 'h1'), default=None, help="the model "
                    "subjects' internal model (issue 24): h0 naive (a force generator), h1 a "
                    'prior representation of muscle dynamics, only its gain learned (default: '
                    "the subject file's, naive)")
    sv.set_defaults(func=_study)
    an = sub.add_parser('analyze', help='offline analyses of recorded studies')
    asub = an.add_subparsers(dest='analysis', required=True)
    vl = asub.add_parser('virtual-limb', help='SPEC B5: learning curves, generalisation, '
                         'dynamics switches, corrective submovements, group statistics',
                         description='Study B analysis (SPEC B5) of virtual-limb session '
                         'sessions: run directories (bags, as nms experiment and nms study '
                         'write them) or .npz files (as nms bag export writes them); a '
                         'directory is searched for both. Bad sessions and voided trials are '
                         'skipped with a reason.')
    vl.add_argument('inputs', nargs='+', metavar='DIR_OR_FILE')
    vl.add_argument('--out', required=True, help='results.json')
    vl.add_argument('--report', help='directory for figures (PNG) and summary.md/.html')
    vl.add_argument('--fit-learning', action='store_true', help="fit SPEC B6's learning "
                    'model to each session: two-rate retentions and rates, the prior gain, '
                    'vigor, motor noise, with profile-likelihood intervals')
    for h, what in (('h0', 'naive internal model'), ('h1', 'muscle prior')):
        vl.add_argument(f'--reference-{h}', metavar='DIR', nargs='+', help=f'sessions of '
                        f'model subjects under {h.upper()} ({what}: nms study virtual-limb '
                        f'--hypothesis {h}); with both references, the analysis says which '
                        "hypothesis each group's sessions support (a likelihood ratio per "
                        'session, calibrated on the references)')
    vl.set_defaults(func=_analyze)
    j = sub.add_parser('joystick', help="a person's input devices (joysticks, gamepads)")
    jsub = j.add_subparsers(dest='joystick_command', required=True)
    jl = jsub.add_parser('list', help='the joysticks SDL sees: index, name, GUID, axes, '
                         'buttons (the device key of nodes.joystick)')
    jl.set_defaults(func=_joystick_list)
    jw = jsub.add_parser('watch', help="read a device's axis as the joystick node would "
                         '(with its axis map), 20 lines a second, until Ctrl-C')
    jw.add_argument('device', nargs='?', default='', help="'' the first, an index, part of "
                    'the name, or the GUID')
    jw.add_argument('--axis', type=int, default=0, help='SDL axis index (default 0)')
    jw.add_argument('--gain', type=float, default=5.0, help='output at full deflection: Nm '
                    'in moment mode, rad in position mode (default 5)')
    jw.add_argument('--dead-band', type=float, default=0.05, help='fraction of the '
                    'deflection read as 0 (default 0.05)')
    jw.add_argument('--invert', action='store_true', help='reverse the axis')
    jw.add_argument('--seconds', type=float, default=0.0, help='stop after this long (0: '
                    'never)')
    jw.set_defaults(func=_joystick_watch)
    jv = jsub.add_parser('virtual', help="drive the virtual joystick of a person's set-up "
                         '(nodes.joystick.device=virtual) from the keyboard or a signal',
                         description='Send the deflection of the virtual joystick that a '
                         "person's experiment attaches with nodes.joystick.device=virtual, "
                         '100 times a second: from the keyboard (left/right arrows or a/d '
                         'step it, 0-9 set it, - flips it, space centres it, q quits) or '
                         'from a test signal (--signal). Try a set-up without a device: '
                         'nms experiment config/experiments/roll_tracking_person.yaml --out '
                         'DIR --set nodes.joystick.device=virtual, then this in a second '
                         'terminal.')
    jv.add_argument('--port', type=int, default=47611, help='the feed port, '
                    'nodes.joystick.virtual_port (default 47611)')
    jv.add_argument('--axis', type=int, default=0, help='the axis to move, '
                    'nodes.joystick.axis (default 0)')
    jv.add_argument('--signal', choices=('sine', 'square', 'triangle'),
                    help='a test signal instead of the keyboard')
    jv.add_argument('--amplitude', type=float, default=0.5, help='of the signal, in full '
                    'deflections (default 0.5)')
    jv.add_argument('--frequency-hz', type=float, default=0.2, help='of the signal '
                    '(default 0.2)')
    jv.add_argument('--step', type=float, default=0.1, help='of an arrow key, in full '
                    'deflections (default 0.1)')
    jv.add_argument('--seconds', type=float, default=0.0, help='stop after this long (0: '
                    'never)')
    jv.set_defaults(func=_joystick_virtual)
    from nms_nodes.ros_cli import add_commands
    add_commands(sub)  # node, topic, param, service: the ros2 command line's
    _add_daemon(sub)
    return p


def _ros_parser() -> argparse.ArgumentParser:
    """The node/topic/param/service commands alone: a command the graph daemon answers
    starts in a fraction of a second (no numpy, no config, no rclpy in this process)."""
    from nms_nodes.ros_cli import add_commands
    p = argparse.ArgumentParser(prog='nms', description=__doc__.splitlines()[0])
    add_commands(p.add_subparsers(dest='command', required=True))
    return p


def _via_daemon(args, argv) -> int:
    """Run a graph command in the graph daemon of its domain (started if none runs)."""
    from nms_nodes import ros_daemon
    from nms_nodes.errors import NmsError
    from nms_nodes.ros_cli import resolve_domain
    domain = resolve_domain(args.domain_id)
    try:
        ans = ros_daemon.request(domain, [*argv, '--domain-id', str(domain)])
    except (OSError, ValueError) as exc:
        raise NmsError(f'the graph daemon of ROS domain {domain} did not answer ({exc}); '
                       f'nms daemon stop --domain-id {domain}, or --no-daemon') from None
    sys.stdout.write(ans['stdout'])
    sys.stderr.write(ans['stderr'])
    return int(ans['code'])


def _daemon(args) -> int:
    from nms_nodes import ros_daemon
    from nms_nodes.ros_cli import resolve_domain
    domain = resolve_domain(args.domain_id)
    if args.daemon_command == 'start':
        st = ros_daemon.start(domain)
        print(f'graph daemon of ROS domain {domain} running (pid {st["pid"]})')
    elif args.daemon_command == 'stop':
        was = ros_daemon.stop(domain)
        print(f'graph daemon of ROS domain {domain} ' + ('stopped' if was else 'not running'))
    else:
        st = ros_daemon.status(domain)
        print(f'graph daemon of ROS domain {domain}: ' + (
            f'running (pid {st["pid"]}, up {st["up_s"]:.0f} s, {st["requests"]} requests)'
            if st else 'not running'))
    return 0


def _add_daemon(sub) -> None:
    d = sub.add_parser('daemon', help='the graph daemon that nms node|topic|param|service '
                       'answer from (as ros2 daemon)',
                       description='One DDS participant per ROS domain that stays joined: '
                       'the graph commands answer from a graph already discovered, in well '
                       'under a second, instead of each joining the graph and looking for '
                       '3.5 s. The first such command starts it; it leaves after two hours '
                       'without a request.')
    dsub = d.add_subparsers(dest='daemon_command', required=True)
    for name, what in (('start', 'start it (if none runs)'), ('stop', 'stop it'),
                       ('status', 'whether it runs')):
        x = dsub.add_parser(name, help=what)
        x.add_argument('--domain-id', type=int, default=None,
                       help='ROS domain (default: ROS_DOMAIN_ID or 0)')
        x.set_defaults(func=_daemon)


def main(argv=None) -> int:
    from nms_nodes.errors import NmsError
    argv = sys.argv[1:] if argv is None else list(argv)
    from nms_nodes.ros_daemon import DAEMON_COMMANDS
    graph = tuple(argv[:2]) in DAEMON_COMMANDS
    parser = _estop_parser() if argv[:1] == ['estop'] else _ros_parser() if graph \
        else build_parser()
    args = parser.parse_args(argv)
    try:
        if graph and not args.no_daemon and os.environ.get('NMS_DAEMON', '1') != '0':
            return _via_daemon(args, argv)
        return args.func(args)
    except NmsError as exc:  # exit 2: bad input, nothing run; 1: a run failed (bag closed)
        print(f'nms: error: {str(exc).splitlines()[0] if str(exc) else type(exc).__name__}',
              file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print('nms: interrupted', file=sys.stderr)
        return 130


def entry():
    """Process entry (the ``nms`` script and ``python -m nms_nodes.cli``).

    Where the command used rclpy (an experiment, an e-stop), the process ends with
    ``os._exit`` once its output is flushed, like the nodes: rclpy's objects destroyed at
    interpreter exit crashed the orchestrator now and then (SIGSEGV after an aborted run
    whose bag and manifest were already written; exit code -11 instead of 1).
    """
    code = main()
    if 'rclpy' in sys.modules:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


if __name__ == '__main__':
    entry()
