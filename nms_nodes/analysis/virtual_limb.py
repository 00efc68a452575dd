"""Study B's learning and generalisation analysis (SPEC B5): ``nms analyze virtual-limb``.

The input is one :class:`SessionData` per session: made in-process from a simulated
:class:`~nms_nodes.science.limb.simulate.Session` (:meth:`SessionData.from_session`) or read
from the NPZ export (:meth:`SessionData.load_npz`, the format ``nms bag export`` writes for
a virtual-limb bag). :func:`analyze` turns a list of them into one JSON-ready result:

- per trial: movement time, absolute error and performance (SPEC B5 scaling, shifted so
  the mean of every subject's first five trials is 0);
- the learning curves (first 5 standard trials, then 20-trial bins: 13 bins for the 240
  standard trials) and a per-subject exponential fit (time constant in trials);
- near, far and switch trials relative to the same block's standard trials;
- corrective submovements in force generator -> muscle switch trials, and where the limb
  would have stopped without them (re-simulated with the science's plant from the
  activation minimum), checked against the model subjects' own record;
- group statistics (a linear mixed model, per-block t-tests, a t-test on time constants),
  each with the test named;
- the speeds the subjects reached, next to SPEC's.

Bad input never raises inside :func:`analyze`: a session whose calibration is missing or
degenerate, that was cut short or is malformed is skipped, a voided trial is left out, and
each gets a one-line reason in ``skipped`` / ``voided_trials``. Choices where SPEC is silent
are marked [choice] here and in docs/analysis_virtual_limb.md.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
import html
import json
import math
from pathlib import Path
import warnings

import numpy as np

from nms_nodes.errors import AnalysisError
from nms_nodes.science.limb.params import (ActivationParams, ACTUATORS, FORCE_GENERATOR,
                                           ForceGeneratorParams, LimbParams, MUSCLE,
                                           MuscleParams, Numerics, PlantParams,
                                           ProtocolParams)
from nms_nodes.science.limb.plant import Plant, PlantState
from nms_nodes.science.limb.protocol import FAR, NEAR, schedule, STANDARD, SWITCH

__all__ = ['AnalysisError', 'AnalysisParams', 'analyze', 'activation_minimum',
           'completed_rows', 'detect_correction', 'find_session_files', 'fit_exponential',
           'FORMAT', 'learning_bins', 'load_sessions', 'mixed_model', 'performance',
           'resimulate_stop', 'run_analyze', 'SAMPLE_COLUMNS', 'SessionData',
           'SPEC_SPEEDS_DEG_S', 'summary_text', 'TRIAL_COLUMNS', 'ttest_1samp', 'ttest_ind',
           'velocity_peaks', 'write_report']

#: The NPZ export's format tag and version (``format`` and ``version`` entries).
FORMAT = 'nms.virtual_limb.session'
VERSION = 1

#: Per-sample columns (SI): t (s), trial (schedule index), target (rad), actuator (name),
#: excitation, activation (1), force (N), l_ce (m; NaN for the force generator), v_ce (m/s;
#: NaN likewise), theta (rad), omega (rad/s).
SAMPLE_COLUMNS = ('t', 'trial', 'target', 'actuator', 'excitation', 'activation', 'force',
                  'l_ce', 'v_ce', 'theta', 'omega')
SAMPLE_UNITS = {'t': 's', 'trial': '1', 'target': 'rad', 'actuator': 'name',
                'excitation': '1', 'activation': '1', 'force': 'N', 'l_ce': 'm',
                'v_ce': 'm/s', 'theta': 'rad', 'omega': 'rad/s'}

#: Per-trial columns, one row per attempt (a voided trial that was repeated has two rows).
TRIAL_COLUMNS = ('index', 'block', 'trial', 'kind', 'target', 'actuator', 'switch', 'voided',
                 'reason', 't_free', 't_left', 't_stop', 'movement_time', 'theta_end',
                 'has_record', 'corrected', 't_correction', 'theta_primary')
TRIAL_UNITS = {'index': '1 (0-based schedule position)', 'block': '1 (1-based)',
               'trial': '1 (1-based in the block)', 'kind': 'standard|near|far|switch',
               'target': 'rad', 'actuator': 'name', 'switch': 'bool', 'voided': 'bool',
               'reason': 'text', 't_free': 's', 't_left': 's', 't_stop': 's',
               'movement_time': 's', 'theta_end': 'rad', 'has_record': 'bool',
               'corrected': 'bool', 't_correction': 's', 'theta_primary': 'rad'}

#: Speeds SPEC B1 quotes for practised subjects (deg/s): mean and peak.
SPEC_SPEEDS_DEG_S = {'mean': 36.0, 'peak': 52.0}

_GROUP_LABEL = {MUSCLE: 'muscle', FORCE_GENERATOR: 'force generator'}


@dataclass(frozen=True)
class AnalysisParams:
    """The analysis's constants (SPEC B5), SI units.

    error_range, time_range : the performance scales absolute error over error_range (rad;
        SPEC 0-13 deg) and movement time over time_range (s; SPEC 0.8-2.3 s) onto [0, 1].
    first_bin, bin_width : learning-curve bins (standard trials): the first ``first_bin``
        trials, then non-overlapping ``bin_width``-trial bins from the first standard trial.
    peak_separation : corrective submovement peaks at least this far apart (s; SPEC 150 ms).
    peak_prominence : [choice] and at least this far apart in speed: each peak stands this
        far above the trough between them (rad/s; SPEC 10 deg/s).
    minimum_depth : the activation minimum is at least this fraction below the peak (SPEC 5%).
    stop_speed, stop_window, resim_timeout : the re-simulated limb has stopped once |omega|
        stays below stop_speed for stop_window (the task's rule, SPEC B4); given up after
        resim_timeout (s).
    tau_bounds : bounds of the exponential fit's time constant (trials).
    tau_max_rel_se : [choice] a fit whose tau has a standard error above this fraction of
        tau has failed (noise alone, fitted, passes this about never; practised model
        subjects' performance fits have 0.1-0.3).
    """

    error_range: tuple = (0.0, math.radians(13.0))
    time_range: tuple = (0.8, 2.3)
    first_bin: int = 5
    bin_width: int = 20
    peak_separation: float = 0.150
    peak_prominence: float = math.radians(10.0)
    minimum_depth: float = 0.05
    stop_speed: float = math.radians(4.0)
    stop_window: float = 0.3
    resim_timeout: float = 10.0
    tau_bounds: tuple = (0.5, 5000.0)
    tau_max_rel_se: float = 0.5


# ------------------------------------------------------------------------------------------
# the input


@dataclass
class SessionData:
    """One session as the analysis reads it.

    NPZ export format (``save_npz``; ``nms bag export`` of a virtual-limb bag writes the
    same): a numpy ``.npz`` archive without pickles holding

    - ``format`` = 'nms.virtual_limb.session', ``version`` = 1 (0-d arrays);
    - ``samples/<c>`` for every c in SAMPLE_COLUMNS, equal lengths, one per 75 Hz frame, in
      time order (SAMPLE_UNITS; strings as unicode arrays);
    - ``trials/<c>`` for every c in TRIAL_COLUMNS, one row per attempt (TRIAL_UNITS); times
      on the samples' clock; NaN where a value does not exist (a voided trial's times, a
      person's correction record: has_record False);
    - ``group`` (the actuator practised with: 'muscle' or 'force_generator'), ``subject``
      (id), ``femg_rest``, ``femg_mvc`` (V; NaN if the calibration is missing),
      ``thresh_factor`` (SPEC B2: 1.35), ``n_scheduled`` (trials in the session's
      schedule; fewer non-voided rows = cut short);
    - ``meta``: a JSON text; its ``plant`` entry (``dataclasses.asdict`` of the
      :class:`PlantParams` the session ran with) is what the re-simulation uses (default
      PlantParams()); anything else is carried along.
    """

    samples: dict
    trials: dict
    group: str
    subject: str
    femg_rest: float
    femg_mvc: float
    thresh_factor: float = 1.35
    n_scheduled: int = 0
    meta: dict = field(default_factory=dict)
    source: str = ''

    @classmethod
    def from_session(cls, session, subject: str = 'model', *, group: str | None = None,
                     plant: PlantParams = PlantParams(),
                     protocol: ProtocolParams = ProtocolParams(),
                     n_scheduled: int | None = None, meta: dict | None = None
                     ) -> 'SessionData':
        """From an in-process simulation (:func:`~nms_nodes.science.limb.simulate.
        simulate_session`) run with ``plant`` and ``protocol``; the group is the actuator
        of its standard trials unless given; the model subject's record becomes the
        correction columns."""
        tr = session.trials
        if group is None:
            std = tr['actuator'][tr['kind'] == STANDARD] if tr else []
            if not len(std):
                raise AnalysisError('session: no standard trial to tell its group by')
            group = str(std[0])
        n = len(tr['index']) if tr else 0
        trials = {c: np.asarray(tr[c]) if n else np.zeros(0) for c in
                  ('index', 'block', 'trial', 'kind', 'target', 'actuator', 'voided',
                   'reason', 't_free', 't_left', 't_stop', 'movement_time', 'theta_end',
                   't_correction', 'theta_primary', 'corrected')}
        trials['switch'] = trials['kind'] == SWITCH
        trials['has_record'] = np.ones(n, bool)
        trials = {c: trials[c] for c in TRIAL_COLUMNS}
        samples = {c: np.asarray(session.samples[c]) for c in SAMPLE_COLUMNS}
        cal = session.calibration
        nsch = len(schedule(group, protocol)) if n_scheduled is None else int(n_scheduled)
        m = {'plant': asdict(plant), 'protocol': asdict(protocol), 'source': 'simulation'}
        m.update(meta or {})
        return cls(samples, trials, group, str(subject), float(cal.femg_rest),
                   float(cal.femg_mvc), float(cal.thresh_factor), nsch, m)

    def save_npz(self, path) -> Path:
        """Write the NPZ export format (see the class docstring)."""
        path = Path(path)
        arrays = {'format': np.array(FORMAT), 'version': np.array(VERSION),
                  'group': np.array(self.group), 'subject': np.array(self.subject),
                  'femg_rest': np.array(float(self.femg_rest)),
                  'femg_mvc': np.array(float(self.femg_mvc)),
                  'thresh_factor': np.array(float(self.thresh_factor)),
                  'n_scheduled': np.array(int(self.n_scheduled)),
                  'meta': np.array(json.dumps(_clean(self.meta)))}
        for c in SAMPLE_COLUMNS:
            arrays[f'samples/{c}'] = _plain(self.samples[c])
        for c in TRIAL_COLUMNS:
            arrays[f'trials/{c}'] = _plain(self.trials[c])
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(path, 'wb') as f:
            np.savez_compressed(f, allow_pickle=False, **arrays)
        return path

    @classmethod
    def load_npz(cls, path) -> 'SessionData':
        """Read the NPZ export format; AnalysisError (one line) if it is not one."""
        path = Path(path)
        try:
            z = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise AnalysisError(f'{path}: not a readable .npz file ({exc})')
        with z:
            keys = set(z.files)
            if 'format' not in keys or str(z['format']) != FORMAT:
                raise AnalysisError(f'{path}: not a virtual-limb session file (no format '
                                    f'{FORMAT!r})')
            if int(z['version']) != VERSION:
                raise AnalysisError(f'{path}: session format version {int(z["version"])}, '
                                    f'this nms reads {VERSION}')
            missing = [k for k in [f'samples/{c}' for c in SAMPLE_COLUMNS]
                       + [f'trials/{c}' for c in TRIAL_COLUMNS]
                       + ['group', 'subject', 'femg_rest', 'femg_mvc', 'n_scheduled']
                       if k not in keys]
            if missing:
                raise AnalysisError(f'{path}: missing {", ".join(missing[:4])}'
                                    + (f' and {len(missing) - 4} more' if len(missing) > 4
                                       else ''))
            try:
                meta = json.loads(str(z['meta'])) if 'meta' in keys else {}
            except ValueError:
                raise AnalysisError(f'{path}: meta is not JSON')
            samples = {c: z[f'samples/{c}'] for c in SAMPLE_COLUMNS}
            trials = {c: z[f'trials/{c}'] for c in TRIAL_COLUMNS}
            return cls(samples, trials, str(z['group']), str(z['subject']),
                       float(z['femg_rest']), float(z['femg_mvc']),
                       float(z['thresh_factor']) if 'thresh_factor' in keys else 1.35,
                       int(z['n_scheduled']), meta if isinstance(meta, dict) else {},
                       str(path))

    @property
    def label(self) -> str:
        return f'{self.subject} ({_GROUP_LABEL.get(self.group, self.group)})'

    def calibration_problem(self) -> str | None:
        """Why the calibration cannot be used (SPEC B2), or None."""
        rest, mvc = self.femg_rest, self.femg_mvc
        if not (math.isfinite(rest) and math.isfinite(mvc)):
            return 'calibration missing (FEMG_REST or FEMG_MVC not recorded)'
        if not rest > 0.0:
            return f'calibration degenerate: FEMG_REST = {rest:.3g} V is not positive'
        if not mvc > self.thresh_factor * rest:
            return (f'calibration degenerate: FEMG_MVC = {mvc:.3g} V is not above '
                    f'FEMG_THRESH = {self.thresh_factor * rest:.3g} V')
        return None

    def problem(self) -> str | None:
        """Why the session cannot be analysed (one line), or None."""
        if self.group not in ACTUATORS:
            return f'group {self.group!r} is not one of {", ".join(ACTUATORS)}'
        n = {len(np.atleast_1d(v)) for v in self.samples.values()}
        if len(n) != 1:
            return 'sample columns of unequal length'
        nt = {len(np.atleast_1d(v)) for v in self.trials.values()}
        if len(nt) != 1:
            return 'trial columns of unequal length'
        cal = self.calibration_problem()
        if cal:
            return cal
        t = np.asarray(self.samples['t'], float)
        if t.size < 2 or not np.all(np.diff(t) > 0):
            return 'sample times missing or not increasing'
        tr = self.trials
        done = np.unique(np.asarray(tr['index'])[~np.asarray(tr['voided'], bool)])
        if nt.pop() == 0 or done.size == 0:
            return 'no completed trial'
        if done.size < self.n_scheduled:
            return (f'cut short: {done.size} of {self.n_scheduled} scheduled trials '
                    'completed')
        return None

    def plant_params(self) -> PlantParams:
        """The PlantParams the session ran with (meta's ``plant``; default PlantParams())."""
        d = self.meta.get('plant')
        if not d:
            return PlantParams()
        return PlantParams(actuator=d['actuator'], limb=LimbParams(**d['limb']),
                           activation=ActivationParams(**d['activation']),
                           muscle=MuscleParams(**d['muscle']),
                           force_generator=ForceGeneratorParams(**d['force_generator']),
                           numerics=Numerics(**d['numerics']), rate_hz=d['rate_hz'])


def _plain(a) -> np.ndarray:
    """An array np.load can read without pickles (object arrays of str -> unicode)."""
    a = np.asarray(a)
    if a.dtype == object:
        a = a.astype(str)
    return a


def _clean(obj):
    """JSON-ready: numpy scalars to Python, NaN and infinities to null, tuples to lists."""
    if isinstance(obj, dict):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [_clean(v) for v in obj.tolist()]
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer,)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, np.str_):
        return str(obj)
    return obj


# ------------------------------------------------------------------------------------------
# measures


def performance(abs_error, movement_time, params: AnalysisParams = AnalysisParams()):
    """Unshifted performance (SPEC B5): minus the distance from the origin of (absolute
    error scaled over error_range, movement time scaled over time_range).

    [choice] A scaled value below 0 (faster than 0.8 s) counts as 0, so that neither a
    faster nor a more accurate movement lowers the performance; above 1 it is not capped.
    """
    e0, e1 = params.error_range
    t0, t1 = params.time_range
    es = np.maximum((np.asarray(abs_error, float) - e0) / (e1 - e0), 0.0)
    ts = np.maximum((np.asarray(movement_time, float) - t0) / (t1 - t0), 0.0)
    return -np.hypot(es, ts)


def learning_bins(n_standard: int, params: AnalysisParams = AnalysisParams()) -> list:
    """Index ranges (into a subject's standard trials) of the learning-curve bins.

    SPEC B5: the first 5 standard trials as one bin, then non-overlapping 20-trial bins:
    [choice] from the first standard trial on, so that 240 standard trials give 1 + 12 = 13
    bins (the first bin is part of the second: the early performance both groups are
    zeroed on). A last bin with fewer than bin_width trials is left out.
    """
    bins = [(0, params.first_bin)] if n_standard >= params.first_bin else []
    k = 0
    while k + params.bin_width <= n_standard:
        bins.append((k, k + params.bin_width))
        k += params.bin_width
    return bins


def _exp_model(n, a, b, tau):
    return a + b * np.exp(-(n - 1.0) / tau)


def fit_exponential(n, y, params: AnalysisParams = AnalysisParams()) -> dict:
    """Least-squares fit of y = a + b exp(-(n - 1)/tau) (scipy curve_fit, bounded tau).

    n : trial numbers (1 = the session's first trial); y : a measure per trial. Returns tau
    (trials), its standard error, asymptote a, amplitude b (y at n = 1 is a + b), ok and,
    if not ok, the reason: too few points, no convergence, tau at a bound (no time constant
    within the bounds describes the data), an undefined covariance, or a standard error
    above tau_max_rel_se of tau.
    """
    from scipy.optimize import curve_fit
    n = np.asarray(n, float)
    y = np.asarray(y, float)
    good = np.isfinite(n) & np.isfinite(y)
    n, y = n[good], y[good]
    out = {'method': 'nonlinear least squares, y = a + b exp(-(n - 1)/tau), scipy '
           'curve_fit (trf) with tau bounded', 'tau': math.nan, 'tau_se': math.nan,
           'asymptote': math.nan, 'amplitude': math.nan, 'n_points': int(n.size),
           'ok': False, 'reason': ''}
    if n.size < 4:
        out['reason'] = f'too few trials to fit ({n.size})'
        return out
    lo, hi = params.tau_bounds
    k = max(3, n.size // 10)
    a0, y0 = float(np.mean(y[-k:])), float(np.mean(y[:k]))
    tau0 = min(max(0.2 * (n.max() - n.min()), lo * 2.0), hi / 2.0)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter('ignore')
            p, cov = curve_fit(_exp_model, n, y, p0=(a0, y0 - a0, tau0),
                               bounds=((-np.inf, -np.inf, lo), (np.inf, np.inf, hi)),
                               method='trf', maxfev=20000)
    except (RuntimeError, ValueError) as exc:
        out['reason'] = f'no convergence ({str(exc).splitlines()[0]})'
        return out
    se = np.sqrt(np.diag(cov)) if np.all(np.isfinite(cov)) else np.full(3, np.nan)
    out.update(tau=float(p[2]), tau_se=float(se[2]), asymptote=float(p[0]),
               amplitude=float(p[1]))
    if p[2] <= lo * 1.001 or p[2] >= hi * 0.999:
        out['reason'] = f'tau at its bound ({p[2]:.4g} trials; bounds {lo:g}-{hi:g})'
    elif not np.isfinite(se[2]):
        out['reason'] = 'covariance undefined (tau not determined by the data)'
    elif se[2] > params.tau_max_rel_se * p[2]:
        out['reason'] = (f'tau not determined: {p[2]:.3g} trials with a standard error of '
                         f'{se[2]:.3g}')
    else:
        out['ok'] = True
    return out


def velocity_peaks(omega, rate_hz: float, params: AnalysisParams = AnalysisParams()):
    """Indices of the angular-velocity peaks of one movement (SPEC B5): local maxima of
    omega at least ``peak_separation`` apart in time and ``peak_prominence`` apart in
    speed ([choice]: each stands that far above the higher trough beside it)."""
    from scipy.signal import find_peaks
    dist = max(1, int(math.ceil(params.peak_separation * rate_hz - 1e-9)))
    pk, _ = find_peaks(np.asarray(omega, float), distance=dist,
                       prominence=params.peak_prominence)
    return pk


def activation_minimum(a, k_peak2: int, lo: int = 0,
                       params: AnalysisParams = AnalysisParams()):
    """(activation peak, activation minimum) sample indices before a second velocity peak.

    SPEC B5: from the second velocity peak back to the nearest activation peak, then
    further back to the preceding local minimum at least ``minimum_depth`` below that peak.
    [choice] Of a flat stretch the latest sample counts (the nearest); the search stops at
    ``lo`` (the first velocity peak): (peak, None) if no such minimum lies after it.
    """
    a = np.asarray(a, float)
    k = int(k_peak2)
    while k > lo and a[k - 1] >= a[k]:
        k -= 1                      # climb back to the activation peak
    kp = k
    thr = (1.0 - params.minimum_depth) * a[kp]
    while k > lo:
        while k > lo and a[k - 1] < a[k]:
            k -= 1                  # down to a local minimum
        if a[k] <= thr:
            return kp, k
        while k > lo and a[k - 1] >= a[k]:
            k -= 1                  # a ripple: over it
    return kp, None


def resimulate_stop(state: PlantState, activation: float, plant: PlantParams,
                    params: AnalysisParams = AnalysisParams()) -> tuple[float, float]:
    """Where the limb would have stopped from ``state`` with activation held (SPEC B5).

    The plant (the science's :class:`Plant`) is stepped at its frame rate with the
    excitation equal to the activation (so it stays there); the stop is the task's rule
    (|omega| < stop_speed for stop_window; the stop is the start of that window). Returns
    (theta at the stop (rad), time from ``state`` to the stop (s)); NaN if it does not stop
    within resim_timeout.
    """
    pl = Plant(plant)
    st = replace(state, activation=float(activation))
    dt = 1.0 / plant.rate_hz
    still = None
    for k in range(int(round(params.resim_timeout * plant.rate_hz)) + 1):
        if abs(st.omega) < params.stop_speed:
            if still is None:
                still = (k, st.theta)
            if (k - still[0]) * dt >= params.stop_window - 1e-9:
                return float(still[1]), still[0] * dt
        else:
            still = None
        st, _ = pl.step(st, activation)
    return math.nan, math.nan


def detect_correction(sd: SessionData, row: int, plant: PlantParams | None = None,
                      params: AnalysisParams = AnalysisParams(), resimulate: bool = True
                      ) -> dict:
    """Corrective submovement detection in one trial (SPEC B5) and, if one is found, the
    re-simulated stop without it.

    The movement is the trial's samples from the limb's release (t_free) to the stop
    (t_stop). More than one velocity peak: a correction; the re-simulation starts at the
    activation minimum before the second peak with the trial's actuator.
    """
    tr, s = sd.trials, sd.samples
    t = s['t']
    i0 = int(np.searchsorted(t, tr['t_free'][row] - 1e-9))
    i1 = int(np.searchsorted(t, tr['t_stop'][row] + 1e-9))
    out = {'detected': False, 'peaks_t': [], 'activation_peak_t': math.nan,
           'activation_min_t': math.nan, 'activation_min': math.nan,
           'theta_resim': math.nan, 'problem': ''}
    if i1 - i0 < 3:
        out['problem'] = 'no samples in the movement'
        return out
    om = np.asarray(s['omega'][i0:i1], float)
    pk = velocity_peaks(om, 1.0 / float(np.median(np.diff(t[i0:i1]))), params)
    out['peaks_t'] = [float(t[i0 + k]) for k in pk]
    if len(pk) < 2:
        return out
    out['detected'] = True
    a = np.asarray(s['activation'][i0:i1], float)
    kp, km = activation_minimum(a, int(pk[1]), int(pk[0]), params)
    out['activation_peak_t'] = float(t[i0 + kp])
    if km is None:
        out['problem'] = 'no activation minimum 5% below the peak after the first peak'
        return out
    out['activation_min_t'] = float(t[i0 + km])
    out['activation_min'] = float(a[km])
    if resimulate:
        j = i0 + km
        act = str(s['actuator'][j])
        pp = replace(plant or sd.plant_params(), actuator=act)
        lce = float(s['l_ce'][j]) if act == MUSCLE else math.nan
        vce = float(s['v_ce'][j]) if act == MUSCLE else math.nan
        st = PlantState(float(s['theta'][j]), float(s['omega'][j]), float(a[km]), lce, vce)
        theta, _ = resimulate_stop(st, float(a[km]), pp, params)
        out['theta_resim'] = theta
        if not math.isfinite(theta):
            out['problem'] = 're-simulated limb did not stop'
    return out


# ------------------------------------------------------------------------------------------
# statistics


def _summary(x) -> dict:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    n = int(x.size)
    return {'n': n, 'mean': float(np.mean(x)) if n else math.nan,
            'sd': float(np.std(x, ddof=1)) if n > 1 else math.nan,
            'se': float(np.std(x, ddof=1) / math.sqrt(n)) if n > 1 else math.nan}


def ttest_ind(a, b, labels=('a', 'b')) -> dict:
    """Welch's two-sample t-test (scipy.stats.ttest_ind, equal_var=False) [choice: Welch,
    since the groups' variances need not be equal], with its name, df, statistic and p."""
    from scipy import stats
    a = np.asarray(a, float)
    b = np.asarray(b, float)
    a, b = a[np.isfinite(a)], b[np.isfinite(b)]
    out = {'test': "Welch's independent two-sample t-test (two-sided)",
           'groups': list(labels), 'n': [int(a.size), int(b.size)],
           'mean': [float(a.mean()) if a.size else math.nan,
                    float(b.mean()) if b.size else math.nan],
           'df': math.nan, 'statistic': math.nan, 'p': math.nan, 'problem': ''}
    if a.size < 2 or b.size < 2:
        out['problem'] = f'needs 2 or more per group, has {a.size} and {b.size}'
        return out
    r = stats.ttest_ind(a, b, equal_var=False)
    out.update(df=float(r.df), statistic=float(r.statistic), p=float(r.pvalue))
    return out


def ttest_1samp(x, popmean: float = 0.0) -> dict:
    """One-sample t-test against popmean (scipy.stats.ttest_1samp), named, df, t, p."""
    from scipy import stats
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    out = {'test': f'one-sample t-test against {popmean:g} (two-sided)', 'n': int(x.size),
           'mean': float(x.mean()) if x.size else math.nan, 'df': math.nan,
           'statistic': math.nan, 'p': math.nan, 'problem': ''}
    if x.size < 2:
        out['problem'] = f'needs 2 or more values, has {x.size}'
        return out
    r = stats.ttest_1samp(x, popmean)
    out.update(df=float(r.df), statistic=float(r.statistic), p=float(r.pvalue))
    return out


def mixed_model(rows: list, measure: str) -> dict:
    """Linear mixed model of a learning-curve measure (SPEC B5; statsmodels MixedLM).

    rows : dicts with subject, group, practice (trial number of the bin's centre) and the
    measure (one row per subject and bin). [choice] Fixed effects: group (force generator
    vs muscle), practice as ln(trial number) (learning curves are near-exponential, so
    linear in the log), and their interaction; a random intercept per subject (the
    repeated measures); REML; Wald z-tests of the fixed effects.
    """
    out: dict = {'test': 'linear mixed model (statsmodels MixedLM, REML): ' + measure
           + ' ~ group * ln(practice), random intercept per subject; Wald z-tests',
           'measure': measure, 'n_obs': 0, 'n_subjects': 0, 'fixed_effects': [],
           'random_intercept_var': math.nan, 'converged': False, 'warnings': [],
           'problem': ''}
    import pandas as pd
    df = pd.DataFrame([r for r in rows if math.isfinite(r.get(measure, math.nan))])
    if df.empty:
        out['problem'] = 'no data'
        return out
    df['ln_practice'] = np.log(df['practice'].astype(float))
    nsub = df['subject'].nunique()
    out.update(n_obs=int(len(df)), n_subjects=int(nsub))
    groups = sorted(df['group'].unique())
    formula = f'{measure} ~ ln_practice'
    if len(groups) == 2:
        df['fg'] = (df['group'] == FORCE_GENERATOR).astype(float)
        formula = f'{measure} ~ fg * ln_practice'
    else:
        out['warnings'].append(f'one group only ({groups[0]}): no group effect')
    if nsub < 2:
        out['problem'] = f'needs 2 or more subjects, has {nsub}'
        return out
    import statsmodels.formula.api as smf
    names = {'Intercept': 'intercept (muscle group at trial 1)' if len(groups) == 2
             else 'intercept (trial 1)', 'fg': 'group: force generator - muscle',
             'ln_practice': 'practice: per unit ln(trial)',
             'fg:ln_practice': 'group x practice'}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter('always')
        try:
            res = smf.mixedlm(formula, df, groups=df['subject']).fit(reml=True)
        except (ValueError, np.linalg.LinAlgError) as exc:
            res = None
            why = str(exc).splitlines()[0]
    if res is None:
        # the random intercept cannot be fitted (too few subjects, or a between-subject
        # variance of zero): the simpler structure, fitted and named, and what would do
        out['problem'] = (f'the mixed model failed ({why}); reported instead: ordinary least '
                          f'squares with standard errors clustered by subject. With '
                          f'{nsub} subjects the random intercept could not be estimated: '
                          f'more subjects (10 or more per group) would let it fit')
        return _clustered_ols(out, smf, formula, df, names)
    out['warnings'] += sorted({str(w.message).splitlines()[0] for w in caught})
    for k, name in names.items():
        if k in res.fe_params.index:
            out['fixed_effects'].append({
                'term': name, 'estimate': float(res.fe_params[k]),
                'se': float(res.bse_fe[k]), 'test': 'Wald z-test', 'df': None,
                'statistic': float(res.tvalues[k]), 'p': float(res.pvalues[k])})
    out['random_intercept_var'] = float(res.cov_re.iloc[0, 0])
    out['converged'] = bool(res.converged)
    return out


def _clustered_ols(out: dict, smf, formula: str, df, names: dict) -> dict:
    """The fallback of :func:`mixed_model`: OLS of the same fixed effects, its standard
    errors clustered by subject (the repeated measures), Wald z-tests."""
    out['fallback'] = ('ordinary least squares, the same fixed effects, standard errors '
                       'clustered by subject; Wald z-tests')
    try:
        codes = df['subject'].astype('category').cat.codes
        res = smf.ols(formula, df).fit(cov_type='cluster', cov_kwds={'groups': codes})
    except (ValueError, ZeroDivisionError, np.linalg.LinAlgError) as exc:
        why = str(exc).splitlines()[0] if str(exc) else 'no degrees of freedom left'
        out['problem'] += (f'; the fallback failed too ({why}: {len(df)} observations '
                           f'for the fixed effects)')
        return out
    for k, name in names.items():
        if k in res.params.index:
            out['fixed_effects'].append({
                'term': name, 'estimate': float(res.params[k]), 'se': float(res.bse[k]),
                'test': 'Wald z-test (clustered OLS)', 'df': None,
                'statistic': float(res.tvalues[k]), 'p': float(res.pvalues[k])})
    return out


# ------------------------------------------------------------------------------------------
# the analysis


def completed_rows(sd: SessionData) -> np.ndarray:
    """The trial-table rows of a session's completed trials in schedule order: per
    schedule index, the last attempt that was not voided."""
    tr = sd.trials
    rows = {int(tr['index'][r]): r for r in np.nonzero(~np.asarray(tr['voided'], bool))[0]}
    return np.array([rows[k] for k in sorted(rows)], int)


def _subject_trials(sd: SessionData, params: AnalysisParams, voided: list) -> dict:
    """Per-trial measures of one session's completed trials (one row per schedule index:
    the last attempt that was not voided)."""
    tr = sd.trials
    vd = np.asarray(tr['voided'], bool)
    for r in np.nonzero(vd)[0]:
        voided.append({'subject': sd.subject, 'group': sd.group,
                       'trial': int(tr['index'][r]) + 1, 'reason': str(tr['reason'][r])})
    order = completed_rows(sd)
    t = np.asarray(sd.samples['t'], float)
    om = np.asarray(sd.samples['omega'], float)
    peak = np.full(order.size, np.nan)
    for j, r in enumerate(order):
        i0 = int(np.searchsorted(t, tr['t_left'][r] - 1e-9))
        i1 = int(np.searchsorted(t, tr['t_stop'][r] + 1e-9))
        if i1 > i0:
            peak[j] = float(np.max(om[i0:i1]))
    mt = np.asarray(tr['movement_time'], float)[order]
    th = np.asarray(tr['theta_end'], float)[order]
    target = np.asarray(tr['target'], float)[order]
    err = th - target
    return {'row': order, 'n': np.asarray(tr['index'], int)[order] + 1,
            'block': np.asarray(tr['block'], int)[order],
            'kind': np.asarray(tr['kind']).astype(str)[order],
            'actuator': np.asarray(tr['actuator']).astype(str)[order],
            'target': target, 'movement_time': mt, 'theta_end': th, 'error': err,
            'abs_error': np.abs(err), 'performance_raw': performance(np.abs(err), mt, params),
            'peak_speed': peak, 'mean_speed': np.abs(th) / mt}


def _relative(d: dict, y, kind: str) -> dict:
    """Per block: mean of ``kind`` trials minus the mean of the block's standard trials."""
    out = {}
    for b in np.unique(d['block']):
        inb = d['block'] == b
        k = inb & (d['kind'] == kind)
        s = inb & (d['kind'] == STANDARD)
        if k.any() and s.any():
            out[int(b)] = float(np.nanmean(y[k]) - np.nanmean(y[s]))
    return out


def _detection_counts(truth, detected) -> dict:
    truth = np.asarray(truth, bool)
    det = np.asarray(detected, bool)
    hits, misses = int(np.sum(truth & det)), int(np.sum(truth & ~det))
    fa, cr = int(np.sum(~truth & det)), int(np.sum(~truth & ~det))
    return {'trials': int(truth.size), 'hits': hits, 'misses': misses, 'false_alarms': fa,
            'correct_rejections': cr,
            'hit_rate': hits / (hits + misses) if hits + misses else math.nan,
            'false_alarm_rate': fa / (fa + cr) if fa + cr else math.nan}


def load_sessions(paths) -> tuple[list, list]:
    """Session files under ``paths`` read: (sessions, skipped [{source, reason}]). A file
    that is not a session, or not readable, is skipped with its reason."""
    from nms_nodes.analysis.limb_bags import session_from_bag
    sessions, skipped = [], []
    for p in find_session_files(paths):
        try:
            sessions.append(session_from_bag(p) if p.is_dir() else SessionData.load_npz(p))
        except AnalysisError as exc:
            skipped.append({'source': str(p), 'reason': str(exc).split(': ', 1)[-1]})
    return sessions, skipped


def find_session_files(paths) -> list:
    """NPZ files named directly, and every ``*.npz`` below a directory named (sorted); a
    virtual-limb bag (a run directory) named or below a directory named."""
    from nms_nodes.analysis.limb_bags import is_limb_bag
    out = []
    for p in paths:
        p = Path(p)
        if p.is_dir() and is_limb_bag(p):
            out.append(p)
        elif p.is_dir():
            out += sorted(p.rglob('*.npz'))
            out += sorted(m.parent for m in p.rglob('metadata.yaml') if is_limb_bag(m.parent))
        elif p.is_file():
            out.append(p)
        else:
            raise AnalysisError(f'{p}: no such file or directory')
    return out


def analyze(sessions, params: AnalysisParams = AnalysisParams(), *,
            skipped: list | None = None, detect_all: bool = True) -> dict:
    """The SPEC B5 analysis of ``sessions`` (SessionData); JSON-ready after :func:`_clean`.

    detect_all : also run the detector on every completed trial (not only force generator
    -> muscle switch trials), to measure its hits, misses and false alarms more widely.
    """
    skipped = list(skipped or [])
    voided: list = []
    used = []
    seen = set()
    for sd in sessions:
        try:
            why = sd.problem()
            if why is None and (sd.group, sd.subject) in seen:
                why = f'subject {sd.subject} of the {sd.group} group appears twice'
            if why is None:
                sd.plant_params()
        except (KeyError, TypeError, ValueError) as exc:
            why = f'malformed session ({type(exc).__name__}: {exc})'
        if why:
            skipped.append({'source': sd.source or sd.label, 'subject': sd.subject,
                            'group': sd.group, 'reason': why})
            continue
        seen.add((sd.group, sd.subject))
        used.append(sd)
    result: dict = {
        'analysis': 'virtual-limb (SPEC B5)', 'params': _clean(asdict(params)),
        'sessions': [], 'skipped': skipped, 'voided_trials': voided,
        'n_sessions': {g: 0 for g in ACTUATORS}}
    per = []
    for sd in used:
        d = _subject_trials(sd, params, voided)
        per.append((sd, d))
        result['sessions'].append({'subject': sd.subject, 'group': sd.group,
                                   'source': sd.source, 'completed_trials': int(d['n'].size),
                                   'voided_attempts': int(np.sum(sd.trials['voided']))})
        result['n_sessions'][sd.group] += 1
    if not per:
        result['problem'] = 'no session could be analysed'
        return result
    # performance zero: the mean of every subject's first first_bin trials (both groups)
    first = np.concatenate([d['performance_raw'][np.argsort(d['n'])][:params.first_bin]
                            for _, d in per])
    shift = float(np.mean(first))
    result['performance_shift'] = shift
    for _, d in per:
        d['performance'] = d['performance_raw'] - shift
    result['trials'] = _trial_table(per)
    result['learning'] = _learning(per, params)
    result['relative'] = _relative_all(per)
    result['detection'] = _detection(per, params, detect_all)
    result['switches'] = _switches(per, result['detection'])
    result['speeds'] = _speeds(per)
    result['statistics'] = _statistics(per, result)
    return result


def _trial_table(per) -> dict:
    cols = ('subject', 'group', 'calibration_ok', 'n', 'block', 'kind', 'actuator',
            'target', 'movement_time', 'theta_end', 'error', 'abs_error', 'performance',
            'peak_speed')
    out: dict = {c: [] for c in cols}
    for sd, d in per:
        m = d['n'].size
        out['subject'] += [sd.subject] * m
        out['group'] += [sd.group] * m
        out['calibration_ok'] += [True] * m
        for c in cols[3:]:
            out[c] += list(d[c])
    out['units'] = {'n': 'trial number in the session (1-based)', 'target': 'rad',
                    'movement_time': 's', 'theta_end': 'rad', 'error': 'rad (signed)',
                    'abs_error': 'rad', 'performance': '1 (SPEC B5)', 'peak_speed': 'rad/s'}
    return out


_MEASURES = ('performance', 'abs_error', 'movement_time')


def _learning(per, params) -> dict:
    subj = []
    for sd, d in per:
        std = np.nonzero(d['kind'] == STANDARD)[0]
        bins = learning_bins(std.size, params)
        curve = {'subject': sd.subject, 'group': sd.group, 'bins': []}
        for lo, hi in bins:
            idx = std[lo:hi]
            curve['bins'].append({'trials': [int(d['n'][idx[0]]), int(d['n'][idx[-1]])],
                                  'practice': float(np.mean(d['n'][idx])),
                                  **{m: float(np.nanmean(d[m][idx])) for m in _MEASURES}})
        curve['fits'] = {m: fit_exponential(d['n'][std], d[m][std], params)
                         for m in _MEASURES}
        subj.append(curve)
    groups = {}
    for g in ACTUATORS:
        cs = [c for c in subj if c['group'] == g]
        if not cs:
            continue
        nb = min(len(c['bins']) for c in cs)
        groups[g] = {'n_subjects': len(cs), 'bins': [
            {'practice': float(np.mean([c['bins'][k]['practice'] for c in cs])),
             **{m: _summary([c['bins'][k][m] for c in cs]) for m in _MEASURES}}
            for k in range(nb)],
            'tau': {m: _summary([c['fits'][m]['tau'] for c in cs if c['fits'][m]['ok']])
                    for m in _MEASURES}}
    failures = [f'{c["subject"]} ({c["group"]}), {m}: {c["fits"][m]["reason"]}'
                for c in subj for m in _MEASURES if not c['fits'][m]['ok']]
    return {'bins_method': 'standard trials: the first 5, then 20-trial bins from the first '
            'standard trial (13 bins for 240); practice = mean trial number of the bin',
            'subjects': subj, 'groups': groups, 'fit_failures': failures}


def _relative_all(per) -> dict:
    out = {}
    for kind in (NEAR, FAR, SWITCH):
        subj = []
        for sd, d in per:
            subj.append({'subject': sd.subject, 'group': sd.group, **{
                m: _relative(d, d[m], kind) for m in _MEASURES + ('error',)}})
        out[kind] = {'subjects': subj, 'groups': _block_summary(subj)}
    return out


def _block_summary(subj) -> dict:
    groups = {}
    for g in ACTUATORS:
        cs = [c for c in subj if c['group'] == g]
        if not cs:
            continue
        ms = [m for m in cs[0] if m not in ('subject', 'group')]
        blocks = sorted({b for c in cs for b in c[ms[0]]})
        groups[g] = {m: {b: _summary([c[m].get(b, math.nan) for c in cs]) for b in blocks}
                     for m in ms}
    return groups


def _detection(per, params, detect_all: bool) -> dict:
    """The detector on force generator -> muscle switch trials (SPEC B5) and, with
    detect_all, on every completed trial; checked against the model subjects' record."""
    rows = []
    for sd, d in per:
        tr = sd.trials
        plant = sd.plant_params()
        for j, r in enumerate(d['row']):
            fg_to_m = bool(d['kind'][j] == SWITCH and sd.group == FORCE_GENERATOR)
            if not (fg_to_m or detect_all):
                continue
            det = detect_correction(sd, int(r), plant, params, resimulate=fg_to_m)
            rec = bool(tr['has_record'][r])
            tc = float(tr['t_correction'][r])
            rows.append({'subject': sd.subject, 'group': sd.group, 'n': int(d['n'][j]),
                         'kind': str(d['kind'][j]), 'fg_to_muscle': fg_to_m,
                         'has_record': rec, 'recorded': bool(tr['corrected'][r]) and rec,
                         # a correction whose burst began after the stop left no second
                         # peak in the movement: the detector cannot see it
                         'recorded_in_movement': bool(tr['corrected'][r]) and rec
                         and tc < float(tr['t_stop'][r]),
                         'theta_end': float(tr['theta_end'][r]),
                         'target': float(tr['target'][r]), **det})
    out: dict = {'method': 'more than one angular-velocity peak between release and stop, '
                 'peaks >= 150 ms apart and each >= 10 deg/s above the trough between them '
                 '(scipy find_peaks distance and prominence); re-simulation from the '
                 'preceding activation minimum (>= 5% below the activation peak before '
                 "the second velocity peak) with activation held, the science's plant, "
                 "the task's stop rule", 'trials': rows, 'against_record': {}}
    for name, sel in (('switch_fg_to_muscle', lambda r: r['fg_to_muscle']),
                      ('all_trials', lambda r: True)):
        rs = [r for r in rows if sel(r) and r['has_record']]
        if not rs:
            continue
        c = _detection_counts([r['recorded'] for r in rs], [r['detected'] for r in rs])
        c['recorded_after_stop'] = int(sum(r['recorded'] and not r['recorded_in_movement']
                                           for r in rs))
        c['in_movement'] = _detection_counts([r['recorded_in_movement'] for r in rs],
                                             [r['detected'] for r in rs])
        out['against_record'][name] = c
    out['problems'] = [f'{r["subject"]} trial {r["n"]}: {r["problem"]}' for r in rows
                       if r['problem']]
    return out


def _switches(per, detection) -> dict:
    """Over- and undershoot of switch trials: the signed end-point error relative to the
    block's standard trials; for force generator -> muscle, the end before correction (the
    re-simulated stop where a correction was detected)."""
    resim = {(r['group'], r['subject'], r['n']): r['theta_resim'] for r in detection['trials']
             if r['fg_to_muscle'] and r['detected']}
    subj = []
    for sd, d in per:
        before = d['theta_end'].copy()
        for j in np.nonzero(d['kind'] == SWITCH)[0]:
            v = resim.get((sd.group, sd.subject, int(d['n'][j])), math.nan)
            if math.isfinite(v):
                before[j] = v
        err = before - d['target']
        rel = _relative(d, err, SWITCH)
        subj.append({'subject': sd.subject, 'group': sd.group, 'error_before_correction':
                     rel, 'mean': float(np.mean(list(rel.values()))) if rel else math.nan})
    groups = {}
    for g in ACTUATORS:
        cs = [c for c in subj if c['group'] == g]
        if cs:
            groups[g] = {'direction': 'muscle -> force generator' if g == MUSCLE
                         else 'force generator -> muscle',
                         'expected': 'overshoot' if g == MUSCLE else 'undershoot',
                         **_summary([c['mean'] for c in cs]),
                         'test': ttest_1samp([c['mean'] for c in cs])}
    return {'method': 'switch trial signed error (end minus target; before correction) '
            "minus the mean signed error of the same block's standard trials; per subject "
            'the mean over blocks', 'subjects': subj, 'groups': groups}


def _speeds(per) -> dict:
    """Peak and mean speeds of practised movements (the last block's standard trials)."""
    out: dict = {'method': 'last block, standard trials: peak = largest omega between '
                 'leaving the start circle and the stop; mean = |end angle| / movement time',
                 'spec_deg_s': SPEC_SPEEDS_DEG_S, 'groups': {}}
    for g in ACTUATORS:
        ps = [(sd, d) for sd, d in per if sd.group == g]
        if not ps:
            continue
        pk, mn = [], []
        for _, d in ps:
            sel = (d['kind'] == STANDARD) & (d['block'] == d['block'].max())
            pk.append(np.degrees(np.nanmean(d['peak_speed'][sel])))
            mn.append(np.degrees(np.nanmean(d['mean_speed'][sel])))
        out['groups'][g] = {'peak_deg_s': _summary(pk), 'mean_deg_s': _summary(mn)}
    return out


def _statistics(per, result) -> dict:
    rows = []
    for c in result['learning']['subjects']:
        for b in c['bins'][1:]:   # [choice] the 20-trial bins: the first-5 bin is inside bin 2
            rows.append({'subject': f'{c["group"]}:{c["subject"]}', 'group': c['group'],
                         'practice': b['practice'], **{m: b[m] for m in _MEASURES}})
    st: dict = {'mixed_models': [mixed_model(rows, m) for m in _MEASURES]}
    labels = (MUSCLE, FORCE_GENERATOR)
    block = []
    trials = result['trials']
    subj = np.array(trials['subject'], dtype=object)
    grp = np.array(trials['group'], dtype=object)
    blk = np.array(trials['block'])
    kind = np.array(trials['kind'])
    perf = np.array(trials['performance'], float)
    keys = sorted(set(zip(grp, subj)))
    for b in sorted(set(blk.tolist())):
        means = {g: [float(np.mean(perf[(grp == g) & (subj == s) & (blk == b)
                                        & (kind == STANDARD)]))
                     for g2, s in keys if g2 == g] for g in labels}
        block.append({'block': int(b), 'measure': 'performance, standard trials',
                      **ttest_ind(means[MUSCLE], means[FORCE_GENERATOR], labels)})
    for kind_name in (NEAR, FAR, SWITCH):
        cs = result['relative'][kind_name]['subjects']
        for b in sorted({b for c in cs for b in c['performance']}):
            v = {g: [c['performance'].get(b, math.nan) for c in cs if c['group'] == g]
                 for g in labels}
            block.append({'block': int(b), 'measure': f'performance, {kind_name} - standard',
                          **ttest_ind(v[MUSCLE], v[FORCE_GENERATOR], labels)})
    cs = result['switches']['subjects']
    for b in sorted({b for c in cs for b in c['error_before_correction']}):
        v = {g: [c['error_before_correction'].get(b, math.nan) for c in cs
                 if c['group'] == g] for g in labels}
        block.append({'block': int(b), 'measure': 'signed error before correction (rad), '
                      'switch - standard', **ttest_ind(v[MUSCLE], v[FORCE_GENERATOR], labels)})
    st['block_t_tests'] = block
    taus = {g: [c['fits']['performance']['tau'] for c in result['learning']['subjects']
                if c['group'] == g and c['fits']['performance']['ok']] for g in labels}
    st['time_constant_t_test'] = {'measure': 'learning time constant of performance '
                                  '(trials)', **ttest_ind(taus[MUSCLE],
                                                          taus[FORCE_GENERATOR], labels)}
    return st


# ------------------------------------------------------------------------------------------
# report


def _fmt_p(p) -> str:
    if p is None or not math.isfinite(p):
        return '-'
    return f'{p:.3g}' if p >= 1e-4 else f'{p:.1e}'


def _fmt(v, f='{:.3g}') -> str:
    return '-' if v is None or not math.isfinite(v) else f.format(v)


def _journal(plt) -> None:
    plt.rcParams.update({'font.size': 8, 'axes.spines.top': False,
                         'axes.spines.right': False, 'axes.linewidth': 0.8,
                         'legend.frameon': False, 'savefig.dpi': 200, 'font.family':
                         'DejaVu Sans', 'xtick.direction': 'out', 'ytick.direction': 'out'})


_COLOURS = {MUSCLE: '#c0392b', FORCE_GENERATOR: '#2c5aa0'}


def _figures(res: dict, out: Path) -> list:
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    _journal(plt)
    pngs = []
    # learning curves
    fig, axs = plt.subplots(1, 3, figsize=(7.2, 2.4))
    ylabels = {'performance': 'performance', 'abs_error': 'absolute error (deg)',
               'movement_time': 'movement time (s)'}
    scale = {'performance': 1.0, 'abs_error': 180.0 / math.pi, 'movement_time': 1.0}
    for ax, m in zip(axs, _MEASURES):
        for g, gd in res['learning']['groups'].items():
            x = [b['practice'] for b in gd['bins']]
            y = np.array([b[m]['mean'] for b in gd['bins']]) * scale[m]
            e = np.array([b[m]['se'] for b in gd['bins']], float) * scale[m]
            ax.errorbar(x, y, yerr=np.nan_to_num(e), fmt='o-', ms=3, lw=1, capsize=2,
                        color=_COLOURS[g], label=f'{_GROUP_LABEL[g]} (n={gd["n_subjects"]})')
        ax.set_xlabel('trial')
        ax.set_ylabel(ylabels[m])
    axs[0].legend(loc='lower right', fontsize=7)
    fig.suptitle('Learning curves, standard trials (mean $\\pm$ s.e.m. over subjects)',
                 fontsize=9)
    fig.tight_layout()
    p = out / 'learning_curves.png'
    fig.savefig(p)
    plt.close(fig)
    pngs.append(p)
    # generalisation and switch bars per block
    fig, axs = plt.subplots(2, 3, figsize=(7.2, 4.4), sharex=True)
    for col, kind in enumerate((NEAR, FAR, SWITCH)):
        gs = res['relative'][kind]['groups']
        for row, m in enumerate(('performance', 'error')):
            ax = axs[row, col]
            if m == 'error' and kind == SWITCH:
                cs = res['switches']['subjects']
                gs_m = _block_summary([{'subject': c['subject'], 'group': c['group'],
                                        'e': c['error_before_correction']} for c in cs])
                data = {g: v['e'] for g, v in gs_m.items()}
            else:
                data = {g: v[m] for g, v in gs.items()}
            for i, (g, blocks) in enumerate((g, data[g]) for g in ACTUATORS if g in data):
                bs = sorted(blocks)
                y = np.array([blocks[b]['mean'] for b in bs])
                e = np.array([blocks[b]['se'] for b in bs], float)
                if m == 'error':
                    y, e = np.degrees(y), np.degrees(e)
                ax.bar(np.array(bs) + (i - 0.5) * 0.38, y, 0.38, yerr=np.nan_to_num(e),
                       capsize=2, color=_COLOURS[g], label=_GROUP_LABEL[g], lw=0)
            ax.axhline(0.0, color='k', lw=0.6)
            ax.set_title(f'{kind}' + (' (before correction)' if kind == SWITCH and m ==
                                      'error' else ''), fontsize=8)
            if col == 0:
                ax.set_ylabel('performance\n(trial - standard)' if m == 'performance'
                              else 'signed error (deg)\n(trial - standard)')
            if row == 1:
                ax.set_xlabel('block')
    axs[0, 0].legend(fontsize=7)
    fig.suptitle('Generalisation and dynamics switches per block (mean $\\pm$ s.e.m.)',
                 fontsize=9)
    fig.tight_layout()
    p = out / 'generalisation_switch.png'
    fig.savefig(p)
    plt.close(fig)
    pngs.append(p)
    return pngs


def write_report(res: dict, out: Path) -> list:
    """Figures (PNG), summary.md and summary.html in ``out``."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    files = _figures(res, out) if res.get('learning') else []
    tables = _tables(res)
    if res.get('learning_model'):
        from nms_nodes.analysis.limb_learning import learning_figures, learning_table
        files += learning_figures(res['learning_model'], out)
        tables.append(learning_table(res['learning_model']))
    md = ['# Study B: learning and generalisation (SPEC B5)', '']
    md += _intro(res)
    for title, head, rows in tables:
        md += ['', f'## {title}', '', '| ' + ' | '.join(head) + ' |',
               '|' + '---|' * len(head)]
        md += ['| ' + ' | '.join(r) + ' |' for r in rows]
    md += [''] + [f'![{p.stem}]({p.name})' for p in files] + ['']
    (out / 'summary.md').write_text('\n'.join(md))
    body = ['<h1>Study B: learning and generalisation (SPEC B5)</h1>']
    body += [f'<p>{html.escape(line.lstrip("- "))}</p>' for line in _intro(res) if line]
    for title, head, rows in tables:
        body.append(f'<h2>{html.escape(title)}</h2><table border="1" cellpadding="3" '
                    'style="border-collapse:collapse">'
                    + '<tr>' + ''.join(f'<th>{html.escape(h)}</th>' for h in head) + '</tr>'
                    + ''.join('<tr>' + ''.join(f'<td>{html.escape(c)}</td>' for c in r)
                              + '</tr>' for r in rows) + '</table>')
    body += [f'<p><img src="{p.name}" width="900"></p>' for p in files]
    (out / 'summary.html').write_text('<!doctype html><meta charset="utf-8"><title>Study B '
                                      'analysis</title>' + ''.join(body))
    return files + [out / 'summary.md', out / 'summary.html']


def _intro(res) -> list:
    n = res['n_sessions']
    lines = [f'- Sessions analysed: {n[MUSCLE]} muscle group, {n[FORCE_GENERATOR]} force '
             f'generator group; skipped: {len(res["skipped"])}; voided trials left out: '
             f'{len(res["voided_trials"])}.']
    lines += [f'- Skipped {s["source"]}: {s["reason"]}' for s in res['skipped']]
    if res.get('problem'):
        lines.append(f'- {res["problem"]}')
    return lines


def _tables(res) -> list:
    if not res.get('learning'):
        return []
    t = []
    rows = []
    for c in res['learning']['subjects']:
        f = c['fits']['performance']
        rows.append([c['subject'], _GROUP_LABEL[c['group']], _fmt(f['tau'], '{:.1f}'),
                     _fmt(f['tau_se'], '{:.1f}'), 'yes' if f['ok'] else f'no: {f["reason"]}'])
    t.append(('Learning time constants (performance, trials)',
              ['subject', 'group', 'tau', 's.e.', 'fit ok'], rows))
    st = res['statistics']
    rows = [[f['term'], _fmt(f['estimate']), _fmt(f['se']), f['test'], _fmt(f['statistic']),
             _fmt_p(f['p'])] for f in st['mixed_models'][0]['fixed_effects']]
    mm = st['mixed_models'][0]
    t.append(('Mixed model: ' + mm['test'] + (f' -- {mm["problem"]}' if mm['problem'] else ''),
              ['term', 'estimate', 's.e.', 'test', 'z', 'p'],
              rows or [[f'no estimate: {mm["problem"] or "no data"}', '', '', '', '', '']]))
    tt = st['time_constant_t_test']
    rows = [[r['measure'] if 'measure' in r else '', str(r.get('block', '')), r['test'],
             _fmt(r['df'], '{:.1f}'), _fmt(r['statistic']), _fmt_p(r['p']),
             r['problem']] for r in [tt] + st['block_t_tests']]
    t.append(('t-tests (muscle vs force generator)',
              ['measure', 'block', 'test', 'df', 't', 'p', 'note'], rows))
    rows = []
    for g, s in res['switches']['groups'].items():
        rows.append([s['direction'], s['expected'], _fmt(np.degrees(s['mean']), '{:+.1f}'),
                     _fmt(np.degrees(s['se']), '{:.1f}'), s['test']['test'],
                     _fmt(s['test']['df'], '{:.0f}'), _fmt(s['test']['statistic']),
                     _fmt_p(s['test']['p'])])
    t.append(('Dynamics switches: signed error before correction relative to standard (deg)',
              ['switch', 'expected', 'mean', 's.e.', 'test', 'df', 't', 'p'], rows))
    rows = []
    for name, c in res['detection']['against_record'].items():
        rows.append([name, str(c['trials']), str(c['hits']), str(c['misses']),
                     str(c['false_alarms']), _fmt(c['hit_rate'], '{:.2f}'),
                     _fmt(c['false_alarm_rate'], '{:.2f}'), str(c['recorded_after_stop'])])
    t.append(("Corrective submovements: detector vs the model subjects' record",
              ['trials', 'n', 'hits', 'misses', 'false alarms', 'hit rate',
               'false-alarm rate', 'recorded, begun after the stop'], rows))
    rows = []
    for g, s in res['speeds']['groups'].items():
        rows.append([_GROUP_LABEL[g], _fmt(s['mean_deg_s']['mean'], '{:.0f}'),
                     _fmt(s['peak_deg_s']['mean'], '{:.0f}'),
                     f'{SPEC_SPEEDS_DEG_S["mean"]:.0f}', f'{SPEC_SPEEDS_DEG_S["peak"]:.0f}'])
    t.append(("Speeds of practised movements (deg/s; last block) next to SPEC's",
              ['group', 'mean', 'peak', 'SPEC mean', 'SPEC peak'], rows))
    return t


def summary_text(res: dict) -> str:
    """A few lines for the terminal."""
    lines = [line.lstrip('- ') for line in _intro(res)]
    if not res.get('learning'):
        return '\n'.join(lines)
    for g, gd in res['learning']['groups'].items():
        tau = gd['tau']['performance']
        lines.append(f'{_GROUP_LABEL[g]}: learning time constant {_fmt(tau["mean"], "{:.1f}")}'
                     f' +- {_fmt(tau["se"], "{:.1f}")} trials (n = {tau["n"]} fits)')
    for g, s in res['switches']['groups'].items():
        lines.append(f'{s["direction"]} switch: {_fmt(np.degrees(s["mean"]), "{:+.1f}")} deg '
                     f'relative to standard before correction ({s["expected"]} expected)')
    c = res['detection']['against_record'].get('switch_fg_to_muscle')
    if c:
        lines.append(f'corrections in force generator -> muscle switches: {c["hits"]} hits, '
                     f'{c["misses"]} misses, {c["false_alarms"]} false alarms')
    return '\n'.join(lines)


def _sessions_in(paths) -> tuple[list, list]:
    files = find_session_files(paths)
    if not files:
        raise AnalysisError(f'no session (.npz file or virtual-limb bag) in '
                            f'{", ".join(str(p) for p in paths)}')
    return load_sessions(files)


def run_analyze(paths, out, report=None, params: AnalysisParams = AnalysisParams(),
                echo=print, fit_learning: bool = False, hypotheses: dict | None = None
                ) -> dict:
    """``nms analyze virtual-limb``: read the session files, analyse, write results.json and
    optionally the report; AnalysisError (one line) for paths that cannot be used, or when
    no session can be analysed (each one's reason echoed first; nothing written).

    hypotheses : ``{'h0': paths, 'h1': paths}`` of reference sessions (model subjects under
        each hypothesis): the analysis then says which one each group's sessions support
        (:func:`nms_nodes.analysis.limb_learning.compare_hypotheses`)."""
    out = Path(out)
    if out.is_dir():
        raise AnalysisError(f'{out}: is a directory; --out must be a file name')
    if report is not None and Path(report).exists() and not Path(report).is_dir():
        raise AnalysisError(f'{report}: exists and is not a directory (--report)')
    if hypotheses is not None and set(hypotheses) != {'h0', 'h1'}:
        raise AnalysisError('the hypothesis test needs reference sessions of both h0 and h1 '
                            '(--reference-h0 and --reference-h1)')
    refs = {h: _sessions_in(p)[0] for h, p in (hypotheses or {}).items()}
    sessions, skipped = _sessions_in(paths)
    res = analyze(sessions, params, skipped=skipped)
    if fit_learning and not res.get('problem'):
        from nms_nodes.analysis.limb_learning import fit_sessions, learning_lines
        used = {(r['group'], r['subject']) for r in res['sessions']}
        res['learning_model'] = fit_sessions(
            [sd for sd in sessions if (sd.group, sd.subject) in used], params=params,
            progress=lambda i, n, who: echo(f'fitting the learning model {i + 1}/{n}: {who}'))
    if refs and not res.get('problem'):
        from nms_nodes.analysis.limb_learning import compare_hypotheses, reference_ratios

        def tell(i, n, who):
            echo(f'hypothesis likelihoods {i + 1}/{n}: {who}')
        used = {(r['group'], r['subject']) for r in res['sessions']}
        res['hypotheses'] = compare_hypotheses(
            [sd for sd in sessions if (sd.group, sd.subject) in used],
            reference_ratios(refs, tell, params=params), tell, params=params)
    echo(summary_text(res))
    if res.get('hypotheses'):
        from nms_nodes.analysis.limb_learning import hypothesis_lines
        for line in hypothesis_lines(res['hypotheses']):
            echo(line)
    if res.get('learning_model'):
        for line in learning_lines(res['learning_model']):
            echo(line)
    for mm in (res.get('statistics') or {}).get('mixed_models', []):
        if mm.get('problem'):  # said where the user reads, not only in results.json
            echo(f'statistics: {mm["measure"]}: {mm["problem"]}')
    if res.get('problem'):   # the reasons are in the lines above; nothing is written
        raise AnalysisError(f'{res["problem"]}: {len(res["skipped"])} skipped')
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        with open(out, 'w') as f:
            json.dump(_clean(res), f, indent=1)
        if report is not None:
            write_report(res, Path(report))
    except OSError as exc:
        raise AnalysisError(f'{exc.filename or out}: cannot write: {exc.strerror or exc}')
    return res


