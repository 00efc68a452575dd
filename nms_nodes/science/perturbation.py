"""SPEC A5, experiment 1: the stick-perturbation test signal, timeline, protocol, and an
in-process reference simulation of one test with a model subject.

SI units inside (rad, rad/s, Nm, s); forces in N only at the protocol's edge (the offset
force at the grip, converted once with the lever r of SPEC A1).

Test signal (SPEC A5) -- choices where SPEC is silent:

* sweep law: **exponential** in frequency, ``w(t) = w0 (w1/w0)^(t/T)``, for both sweeps
  (0.5 -> 18 rad/s rising, 150 -> 15 rad/s falling): equal time per octave, so each
  decade of the 36:1 and 10:1 ranges gets its share (a linear law would spend most of the
  rising sweep above 9 rad/s);
* amplitudes: the rising sweep follows the envelope ``c1 x_max / sqrt(1 + (w/w_c)^4)``,
  ``w_c = sqrt(a_max / x_max)`` (position-limited at low frequency, acceleration-limited
  above w_c = 14.7 rad/s); the falling sweep gets, at every instant, the acceleration the
  rising one leaves, ``A2 = c2 (a_max - A1 w1^2 / c1) / w2^2`` -- at the start nearly all
  of a_max, at the end (where the sweeps cross, 15.6 rad/s at 2.81 s) the remainder;
* both ends tapered by raised-cosine ramps, so the stick starts and ends at rest: 0.1 s at
  the start (the falling sweep starts at 150 rad/s, 15 cycles of the ramp) and 0.3 s at the
  end (a shorter ramp on the rising sweep's 18 rad/s would add more acceleration, 2 W' w A,
  than the sweep itself has);
* c1, c2 solved so that max |x_s| = x_max and max |x_s''| = a_max exactly.
  The velocity limit holds but cannot be reached: for any signal that starts and ends at
  rest, ``max|x'| <= sqrt(2 max|x| max|x''|)`` (Landau-Kolmogorov on the line) = 5.79 rad/s
  < 6 rad/s with SPEC's other two limits; the designed signal reaches 3.47 rad/s.
* mirror image: ``-x_s(t)`` (the same test with the stick pushed the other way first).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import linalg, signal

from nms_nodes.science import emg
from nms_nodes.science.models import ADMITTANCE, arm_stick_ss, POSITION, ServoModel
from nms_nodes.science.params import ArmParams, LEVER_M, RATE_HZ, StickParams

__all__ = ['A_MAX', 'COCONTRACTION', 'coloured_psd', 'coloured_ss', 'coloured_variance',
           'CROSSFEED', 'design_test_signal', 'EMG_DRIVE', 'EMG_GAIN_V', 'excitation_of', 'foh',
           'isometric_gain', 'ModelSubject', 'NoiseModel', 'OFFSET_FORCES_N', 'OMEGA_W',
           'poly_hold', 'protocol', 'psd_sqrt', 'raised_cosine_taper', 'RAMP_S', 'REPETITIONS',
           'RUN_IN_S', 'RUN_OUT_S', 'SIGNALS', 'simulate_calibration', 'simulate_test',
           'spec_test_signal', 'sweep_phase', 'SWEEPS', 'TEST_S', 'TestRecord', 'TestSignal',
           'TestSpec', 'Timeline', 'V_MAX', 'van_loan', 'X_MAX', 'ZETA_W']

#: SPEC A5 test-signal limits on the commanded x_s: rad, rad/s, rad/s^2.
X_MAX, V_MAX, A_MAX = 0.279, 6.0, 60.0
#: SPEC A5 sweeps (start, end) rad/s, and the test signal's duration (s).
SWEEPS = ((0.5, 18.0), (150.0, 15.0))
TEST_S = 2.9
#: [choice] raised-cosine ramps at the start and the end of the test signal (s).
RAMP_S = (0.1, 0.3)
#: SPEC A5 timeline (s).
RUN_IN_S, RUN_OUT_S = 5.0, 2.0
#: SPEC A5 protocol: 13 offset forces at the grip (N, + = push left = medial rotation),
#: 2 signals (+1 the signal, -1 its mirror image), 5 repetitions.
OFFSET_FORCES_N = tuple(np.linspace(-12.0, 15.0, 13))
SIGNALS = (1, -1)
REPETITIONS = 5


def sweep_phase(t, w0: float, w1: float, duration: float):
    """Phase (rad) and frequency (rad/s) of an exponential sweep w0 -> w1 over duration."""
    t = np.asarray(t, float)
    k = np.log(w1 / w0) / duration
    return w0 * np.expm1(k * t) / k, w0 * np.exp(k * t)


def raised_cosine_taper(t, duration: float, ramp) -> np.ndarray:
    """1 inside, raised-cosine ramps of ``ramp = (start, end)`` s, 0 outside [0, duration]."""
    t = np.asarray(t, float)
    u = np.clip(np.minimum(t / ramp[0], (duration - t) / ramp[1]), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * u)


@dataclass(frozen=True)
class TestSignal:
    """SPEC A5's commanded stick position: two exponential sweeps, tapered (module text).

    ``c1``, ``c2`` scale the sweeps' envelopes (solved by :func:`design_test_signal`);
    ``sign`` = -1 is the mirror image. ``x(t)`` is the command (rad) for t in s from the
    test signal's start, zero outside [0, duration].
    """

    c1: float = 1.0
    c2: float = 1.0
    sign: int = 1
    duration: float = TEST_S
    sweeps: tuple = SWEEPS
    x_max: float = X_MAX
    a_max: float = A_MAX
    ramp: tuple = RAMP_S

    def parts(self, t):
        """(rising, falling) sweeps (rad) before the taper and the sign."""
        (a0, a1), (b0, b1) = self.sweeps
        ph1, w1 = sweep_phase(t, a0, a1, self.duration)
        ph2, w2 = sweep_phase(t, b0, b1, self.duration)
        wc2 = self.a_max / self.x_max
        env1 = self.x_max / np.sqrt(1.0 + (w1 * w1 / wc2) ** 2)
        env2 = (self.a_max - env1 * w1 * w1) / (w2 * w2)
        return self.c1 * env1 * np.sin(ph1), self.c2 * env2 * np.sin(ph2)

    def x(self, t) -> np.ndarray:
        t = np.asarray(t, float)
        p1, p2 = self.parts(t)
        return self.sign * raised_cosine_taper(t, self.duration, self.ramp) * (p1 + p2)

    def mirror(self) -> 'TestSignal':
        return replace(self, sign=-self.sign)

    def peaks(self, dt: float = 2e-5) -> tuple[float, float, float]:
        """(max |x|, max |x'|, max |x''|) on a grid of dt (s), derivatives by 2nd-order
        central differences (error ~ dt^2 x''''/12: below 1e-4 rad/s^2 at dt = 2e-5)."""
        t = np.arange(-2 * dt, self.duration + 2 * dt, dt)
        x = self.x(t)
        v = np.gradient(x, dt)
        a = np.diff(x, 2) / dt ** 2
        return float(np.max(np.abs(x))), float(np.max(np.abs(v))), float(np.max(np.abs(a)))


def design_test_signal(*, x_max: float = X_MAX, a_max: float = A_MAX, v_max: float = V_MAX,
                       duration: float = TEST_S, sweeps=SWEEPS, ramp=RAMP_S,
                       dt: float = 2e-5) -> TestSignal:
    """The test signal with c1, c2 such that max |x| = x_max and max |x''| = a_max to 1e-9
    (Newton on the log peaks against log c1, log c2). Raises ValueError if it does not
    converge or the velocity limit is exceeded (it cannot be, module text)."""
    s = TestSignal(1.0, 1.0, 1, duration, tuple(sweeps), x_max, a_max, tuple(ramp))
    target = np.log([x_max, a_max])

    def logpeaks(lc):
        px, _, pa = replace(s, c1=np.exp(lc[0]), c2=np.exp(lc[1])).peaks(dt)
        return np.log([px, pa])

    lc = np.zeros(2)
    for _ in range(30):
        f = logpeaks(lc) - target
        if np.max(np.abs(f)) < 1e-10:
            break
        J = np.column_stack([(logpeaks(lc + d) - logpeaks(lc - d)) / 2e-6
                             for d in np.eye(2) * 1e-6])
        lc = lc - np.linalg.solve(J, f)
    s = replace(s, c1=float(np.exp(lc[0])), c2=float(np.exp(lc[1])))
    px, pv, pa = s.peaks(dt)
    if abs(px / x_max - 1) > 1e-8 or abs(pa / a_max - 1) > 1e-8 or pv > v_max:
        raise ValueError(f'no test signal meets the limits: |x| {px:.4f}, |v| {pv:.3f}, '
                         f'|a| {pa:.2f}')
    return s


#: :func:`design_test_signal`'s c1, c2 for SPEC A5's limits (it takes ~1 s, too long for a
#: node's start or a run's prepare; test_perturbation.py checks them against the design).
SPEC_C = (0.9376521581859487, 0.8743373267793749)
_DESIGNED: dict = {}


def spec_test_signal(sign: int = 1) -> TestSignal:
    """SPEC A5's test signal (sign +1) or its mirror image (-1)."""
    if 's' not in _DESIGNED:
        _DESIGNED['s'] = TestSignal(*SPEC_C)
    s = _DESIGNED['s']
    return s if sign == 1 else s.mirror()


@dataclass(frozen=True)
class Timeline:
    """One test (SPEC A5): run-in, test signal, run-out (s) at ``rate_hz``; sample indices
    of the test signal's first sample and the run-out's first sample."""

    run_in: float = RUN_IN_S
    test: float = TEST_S
    run_out: float = RUN_OUT_S
    rate_hz: float = RATE_HZ

    @property
    def start(self) -> int:
        return int(round(self.run_in * self.rate_hz))

    @property
    def stop(self) -> int:
        return self.start + int(round(self.test * self.rate_hz))

    @property
    def n(self) -> int:
        return self.stop + int(round(self.run_out * self.rate_hz))

    def t(self) -> np.ndarray:
        """Sample times (s) from the run-in's start."""
        return np.arange(self.n) / self.rate_hz

    def mode(self) -> np.ndarray:
        """(n,) servo mode per sample: ADMITTANCE in run-in and run-out, POSITION in the test."""
        m = np.full(self.n, ADMITTANCE)
        m[self.start:self.stop] = POSITION
        return m


@dataclass(frozen=True)
class TestSpec:
    """One test of the protocol: its place in the run order, offset force at the grip (N),
    signal (+1 the test signal, -1 its mirror image) and repetition (0-based)."""

    index: int
    offset_force: float
    signal: int
    repetition: int

    def offset_moment(self, lever: float = LEVER_M) -> float:
        """Offset moment about the elbow (Nm): force at the grip times the lever (SPEC A1)."""
        return self.offset_force * lever


def protocol(seed: int, *, forces=OFFSET_FORCES_N, signals=SIGNALS,
             repetitions: int = REPETITIONS) -> list[TestSpec]:
    """SPEC A5's 13 x 2 x 5 = 130 tests in a seeded random order."""
    cells = [(f, s, r) for f in forces for s in signals for r in range(repetitions)]
    order = np.random.default_rng(seed).permutation(len(cells))
    return [TestSpec(i, float(cells[j][0]), int(cells[j][1]), int(cells[j][2]))
            for i, j in enumerate(order)]


# --- noise and discretisation ---------------------------------------------------------------

#: SPEC A5 coloured activation noise: 2nd-order low-pass, omega_w (rad/s), zeta_w.
OMEGA_W, ZETA_W = 2 * np.pi * 1.0, 0.75


def coloured_ss(omega: float = OMEGA_W, zeta: float = ZETA_W):
    """(A, G) of the unit-DC-gain 2nd-order low-pass q'' + 2 zeta omega q' + omega^2 q =
    omega^2 w, states [q, q']."""
    return (np.array([[0.0, 1.0], [-omega * omega, -2.0 * zeta * omega]]),
            np.array([[0.0], [omega * omega]]))


def coloured_variance(intensity: float, omega: float = OMEGA_W, zeta: float = ZETA_W):
    """Stationary variance of that low-pass's output for white w of (two-sided) intensity
    ``intensity`` (unit^2 s): intensity * omega / (4 zeta)."""
    return intensity * omega / (4.0 * zeta)


def coloured_psd(w, intensity: float, omega: float = OMEGA_W, zeta: float = ZETA_W):
    """Two-sided spectrum (unit^2 per rad/s) of the output: intensity |H(jw)|^2 / (2 pi)."""
    s = 1j * np.asarray(w, float)
    H = omega ** 2 / (s * s + 2 * zeta * omega * s + omega ** 2)
    return intensity * np.abs(H) ** 2 / (2 * np.pi)


def poly_hold(A: np.ndarray, B: np.ndarray, h: float, degree: int) -> list[np.ndarray]:
    """Exact discretisation of x' = A x + B u over one step h for a polynomial input
    u(tau) = sum_i c_i tau^i / i!: x(h) = Phi x(0) + sum_i M_i c_i. Returns
    [Phi, M_0, ..., M_degree], M_i = int_0^h e^{A (h - tau)} B tau^i / i! dtau (one matrix
    exponential of the chained system)."""
    n, m = B.shape
    N = n + m * (degree + 1)
    Z = np.zeros((N, N))
    Z[:n, :n] = A
    Z[:n, n:n + m] = B
    for i in range(degree):
        Z[n + i * m:n + (i + 1) * m, n + (i + 1) * m:n + (i + 2) * m] = np.eye(m)
    E = linalg.expm(Z * h)
    return [E[:n, :n]] + [E[:n, n + i * m:n + (i + 1) * m] for i in range(degree + 1)]


def psd_sqrt(P: np.ndarray) -> np.ndarray:
    """L with L L^T = P for a symmetric positive semi-definite P (eigen-decomposition: a
    Van Loan covariance of a few noise inputs into many states is singular to rounding)."""
    lam, U = np.linalg.eigh(0.5 * (P + P.T))
    return U * np.sqrt(np.clip(lam, 0.0, None))


def foh(A: np.ndarray, B: np.ndarray, h: float):
    """First-order hold: x_{k+1} = Phi x_k + G0 u_k + G1 u_{k+1} (u linear over the step)."""
    Phi, M0, M1 = poly_hold(A, B, h, 1)
    return Phi, M0 - M1 / h, M1 / h


def van_loan(A: np.ndarray, G: np.ndarray, intensity, h: float) -> np.ndarray:
    """Covariance over one step h of the state driven by white noise of intensity matrix
    ``intensity`` (unit^2 s) through G: int_0^h e^{A s} G W G^T e^{A^T s} ds."""
    n = A.shape[0]
    W = np.atleast_2d(intensity)
    Z = np.zeros((2 * n, 2 * n))
    Z[:n, :n] = -A
    Z[:n, n:] = G @ W @ G.T
    Z[n:, n:] = A.T
    E = linalg.expm(Z * h)
    Q = E[n:, n:].T @ E[:n, n:]
    return 0.5 * (Q + Q.T)


@dataclass(frozen=True)
class NoiseModel:
    """Noise of SPEC A5's estimation model -- the [choice] SPEC asks to document:

    * ``qw_sd`` (Nm): SPEC's "w = 2 Nm" read as the stationary sd of the coloured moment
      m_max q_w (w, white, drives q_w through the 2nd-order low-pass; its continuous
      intensity follows, :meth:`w_intensity`). This reading holds at any sample rate;
      as a per-sample sd of m_max w it is 30.9 Nm at 500 Hz (:meth:`w_sd_per_sample`).
    * ``v_sd`` (Nm): the white measurement noise on m_s, sd per sample at ``rate_hz``.

    Why this reading (:mod:`nms_nodes.science.hardware_id`, bench/hardware_id_mc.py
    --design): read instead as 2 Nm per 500 Hz sample of m_max w (q_w of 0.13 Nm sd), the
    bound of one recording of subject 3 would be 2-5 % of SPEC A2's run-to-run sigma
    (I_a's spread 40 times what the data allow). Read as here, it is 26 % (B_m) and 35 %
    (K_pec) of that sigma, whose spread also holds the change with the offset force.
    """

    qw_sd: float = 2.0
    v_sd: float = 0.1
    rate_hz: float = RATE_HZ
    omega_w: float = OMEGA_W
    zeta_w: float = ZETA_W

    def w_intensity(self, m_max: float) -> float:
        """Intensity (1^2 s) of w in activation units (w = moment / m_max)."""
        return (self.qw_sd / m_max) ** 2 / coloured_variance(1.0, self.omega_w, self.zeta_w)

    def w_sd_per_sample(self) -> float:
        """sd (Nm) of m_max w as white noise held over one sample at rate_hz."""
        return float(self.qw_sd * np.sqrt(self.rate_hz
                                          / coloured_variance(1.0, self.omega_w,
                                                              self.zeta_w)))

    @classmethod
    def per_sample(cls, w_sd: float, **kw) -> 'NoiseModel':
        """The other reading: w_sd (Nm) the sd per sample of m_max w at rate_hz."""
        rate = kw.get('rate_hz', RATE_HZ)
        var1 = coloured_variance(1.0, kw.get('omega_w', OMEGA_W), kw.get('zeta_w', ZETA_W))
        return cls(qw_sd=float(w_sd * np.sqrt(var1 / rate)), **kw)


# --- model subject and reference simulation -------------------------------------------------

#: [choice] model subject's EMG: sd (V) at full excitation per channel (:data:`emg.CHANNELS`),
#: co-contraction excitation, and the drive of each channel: +1 medial, -1 lateral,
#: 0.5 deltoid anterior (a weak medial rotator), 0 biceps (co-contraction only).
EMG_GAIN_V = (300e-6, 250e-6, 200e-6, 150e-6, 250e-6, 200e-6, 120e-6)
EMG_DRIVE = (1.0, 1.0, -1.0, -1.0, -1.0, 0.5, 0.0)
COCONTRACTION = 0.02
#: [choice] cardiac cross-feed gain into each channel (trunk muscles pick up the heart).
CROSSFEED = (0.05, 0.04, 0.0, 0.03, 0.01, 0.0, 0.0)


@dataclass(frozen=True)
class ModelSubject:
    """Model subject of SPEC A5's reference simulation.

    arm : hardware (SPEC A2).
    K_q, tau_q : activation -> q_m, q_c = K_q/(1 + tau_q s) q_ideal, with q_ideal the
        noise-free SRE of the activation (the SRE filter applied to the activation itself),
        so that the estimation model K_q/(1 + tau_q s) q_e is the truth up to the EMG's
        noise [choice: tau_q = 0.05 s].
    activation_sd : sd of the subject's activation fluctuation seen in the EMG (units of
        q, moment / m_max), coloured like q_w [choice: 0.02, 0.8 Nm].
    noise : w (unseen activation noise) and v (moment measurement noise).
    """

    arm: ArmParams
    K_q: float = 1.0
    tau_q: float = 0.05
    activation_sd: float = 0.02
    noise: NoiseModel = field(default_factory=NoiseModel)
    emg_gain_v: tuple = EMG_GAIN_V
    emg_drive: tuple = EMG_DRIVE
    cocontraction: float = COCONTRACTION
    baseline_v: float = emg.BASELINE_V
    crossfeed: tuple = CROSSFEED


def excitation_of(subject: ModelSubject, a) -> np.ndarray:
    """(n, 7) channel excitations from the signed activation a (n,): co-contraction plus
    the medial drive max(a, 0) or the lateral drive max(-a, 0)."""
    a = np.asarray(a, float)[:, None]
    d = np.asarray(subject.emg_drive, float)[None, :]
    return subject.cocontraction + np.where(d >= 0, d * np.maximum(a, 0.0),
                                            -d * np.maximum(-a, 0.0))


def isometric_gain(arm: ArmParams) -> float:
    """Static stick moment per unit q_m with the stick held at x_s = 0 (Nm):
    m_max / (1 + K_pec / K_c) (the skin lets the limb move m_s / K_c, the parallel
    elastic takes its share)."""
    return arm.m_max / (1.0 + arm.K_pec / arm.K_c)


def simulate_calibration(subject: ModelSubject, rng: np.random.Generator, *,
                         moments=np.linspace(-8.0, 8.0, 9), hold_s: float = 4.0,
                         rate_hz: float = RATE_HZ) -> emg.Calibration:
    """SPEC A5's isometric calibration on the model subject: hold each moment (Nm) for
    hold_s with the stick fixed, SRE of the last 3/4 of each hold, least squares."""
    levels = []
    n = int(hold_s * rate_hz)
    for M in moments:
        a = np.full(n, M / isometric_gain(subject.arm) / subject.K_q)
        raw = emg.synthesize_emg(excitation_of(subject, a), rate_hz, rng,
                                 gain_v=np.asarray(subject.emg_gain_v),
                                 baseline_v=subject.baseline_v)
        levels.append(emg.smoothed_rectified(raw, rate_hz)[n // 4:].mean(axis=0))
    return emg.calibrate(np.array(levels), np.asarray(moments, float), subject.arm.m_max)


def _coloured_sequence(n, sd, rate_hz, rng, omega=OMEGA_W, zeta=ZETA_W):
    """(n,) exact samples of the stationary coloured noise with output sd ``sd``."""
    A, G = coloured_ss(omega, zeta)
    h = 1.0 / rate_hz
    q = sd * sd / coloured_variance(1.0, omega, zeta)
    Phi = linalg.expm(A * h)
    Q = van_loan(A, G, q, h)
    L = psd_sqrt(Q)
    x = psd_sqrt(linalg.solve_discrete_lyapunov(Phi, Q)) @ rng.standard_normal(2)
    out = np.empty(n)
    e = rng.standard_normal((n, 2)) @ L.T
    for k in range(n):
        out[k] = x[0]
        x = Phi @ x + e[k]
    return out


@dataclass
class TestRecord:
    """One simulated test at rate_hz, all (n,) unless noted; t (s) from the run-in start.

    x_cmd (rad, position command; NaN outside the test), x_s (rad), m_s (Nm, measured:
    with v), m_s_true (Nm), q_m, q_w, q_c, a (activation), q_e (calibrated EMG estimate),
    emg_raw (n, 7) (V), cardiac (n,) (V), sre (n, 7) (V), score (n,) (error bar, fraction of
    full deflection, from the test signal's start); timeline, spec, subject.
    """

    t: np.ndarray
    x_cmd: np.ndarray
    x_s: np.ndarray
    m_s: np.ndarray
    m_s_true: np.ndarray
    q_m: np.ndarray
    q_w: np.ndarray
    q_c: np.ndarray
    a: np.ndarray
    q_e: np.ndarray
    emg_raw: np.ndarray
    cardiac: np.ndarray
    sre: np.ndarray
    score: np.ndarray
    timeline: Timeline
    spec: TestSpec
    subject: ModelSubject


def simulate_test(subject: ModelSubject, spec: TestSpec, rng: np.random.Generator, *,
                  calibration: emg.Calibration | None = None,
                  stick: StickParams = StickParams.from_table(1),
                  timeline: Timeline = Timeline(), cardiac: bool = True,
                  ideal_q_e: bool = False) -> TestRecord:
    """Reference simulation of one SPEC A5 test at timeline.rate_hz (in process, no ROS).

    Run-in and run-out: the stick simulates ``stick`` (admittance) and its servo adds
    -offset moment, so holding the stick neutral takes the offset moment; the subject's
    static activation holds that equilibrium at x_s = 0. Test: position mode (servo of
    ``stick``, SPEC A1: 50 Hz, critically damped) following x_s(start) + the test signal
    (``spec.signal`` = -1: its mirror image). q_m = static + q_c + q_w; m_s measured with
    white noise v. EMG: the activation through :func:`excitation_of` and
    :func:`emg.synthesize_emg` (with cardiac cross-feed if ``cardiac``, removed again by
    :func:`emg.remove_cardiac`), SRE, and q_e = calibration(SRE) (default: a calibration
    simulated on this subject with ``rng``). The arm, stick and q_w are integrated exactly
    (matrix exponential; inputs first-order hold, q_w's white noise continuous).
    ``ideal_q_e``: q_e is what a noise-free EMG and an exact calibration would give,
    q_ideal K_q / (1 + K_pec / K_c) (see ``hardware_id.expected_K_q``): the estimation
    model then holds exactly, for checking the estimator on its own.
    """
    arm, nz = subject.arm, subject.noise
    fs = timeline.rate_hz
    h = 1.0 / fs
    n, i0, i1 = timeline.n, timeline.start, timeline.stop
    if calibration is None and not ideal_q_e:
        calibration = simulate_calibration(subject, rng, rate_hz=fs)
    M = spec.offset_moment(stick.lever)
    # static activation that holds x_s = 0 against the servo's -M (isometric equilibrium)
    q0 = M / isometric_gain(arm)
    a = q0 / subject.K_q + _coloured_sequence(n, subject.activation_sd, fs, rng,
                                              nz.omega_w, nz.zeta_w)
    sos = signal.butter(emg.SRE_ORDER, emg.SRE_CUTOFF_HZ, fs=fs, output='sos')
    q_ideal = signal.sosfilt(sos, a, zi=signal.sosfilt_zi(sos) * a[0])[0]
    # q_c = K_q / (1 + tau_q s) q_ideal, first-order hold, from its steady state
    Ac, Bc = np.array([[-1.0 / subject.tau_q]]), np.array([[subject.K_q / subject.tau_q]])
    Pc, G0c, G1c = foh(Ac, Bc, h)
    q_c = np.empty(n)
    z = subject.K_q * q_ideal[0]
    for k in range(n):
        q_c[k] = z
        if k + 1 < n:
            z = Pc[0, 0] * z + G0c[0, 0] * q_ideal[k] + G1c[0, 0] * q_ideal[k + 1]
    # arm + stick (5 states) + q_w filter (2): inputs [q_c, u_servo]
    Aw, Gw = coloured_ss(nz.omega_w, nz.zeta_w)
    qw_int = nz.w_intensity(arm.m_max)
    maps = {}
    for mode in (ADMITTANCE, POSITION):
        ss = arm_stick_ss(arm, ServoModel.of(stick, mode))
        A = np.zeros((7, 7))
        A[:5, :5] = ss.A
        A[:5, 5] += ss.B[:, 0]                # q_w enters as q_m
        A[5:, 5:] = Aw
        B = np.zeros((7, 2))
        B[:5, 0] = ss.B[:, 0]
        B[:5, 1] = ss.B[:, 2]
        G = np.zeros((7, 1))
        G[5:] = Gw
        Phi, G0, G1 = foh(A, B, h)
        Q = van_loan(A, G, qw_int, h)
        L = psd_sqrt(Q)
        maps[mode] = (Phi, G0, G1, L)
    C_ms = np.array([0.0, arm.K_c, arm.B_c, -arm.K_c, -arm.B_c, 0.0, 0.0])
    sig = spec_test_signal(spec.signal)
    modes = timeline.mode()
    u_servo = np.full(n, -M)                  # admittance: the servo's offset moment
    x_cmd = np.full(n, np.nan)
    # equilibrium at x_s = 0 with q_m = q_c[0] (+ q_w from its stationary distribution)
    Pw = linalg.solve_discrete_lyapunov(linalg.expm(Aw * h), van_loan(Aw, Gw, qw_int, h))
    qw0 = psd_sqrt(Pw) @ rng.standard_normal(2)
    # statics at x_s = 0 (stick at rest: m_s = M): K_c x_l = M, K_e (x_m - x_l) = K_pec x_l
    # + M, which q0 holds; the run-in's first seconds settle q_w's start
    x_l0 = M / arm.K_c
    x_m0 = x_l0 + (arm.K_pec * x_l0 + M) / arm.K_e
    x = np.array([x_m0, x_l0, 0.0, 0.0, 0.0, qw0[0], qw0[1]])
    X = np.empty((n, 7))
    e = rng.standard_normal((n, 7))
    for k in range(n):
        X[k] = x
        if k + 1 == n:
            break
        if k == i0:
            x_cmd[i0:i1 + 1] = x[3] + sig.x(np.arange(i1 + 1 - i0) * h)
        md = modes[k]
        Phi, G0, G1, L = maps[md]
        if md == POSITION:
            u0, u1 = np.array([q_c[k], x_cmd[k]]), np.array([q_c[k + 1], x_cmd[k + 1]])
        else:
            u0, u1 = np.array([q_c[k], u_servo[k]]), np.array([q_c[k + 1], u_servo[k + 1]])
        x = Phi @ x + G0 @ u0 + G1 @ u1 + L @ e[k]
    x_cmd[i1:] = np.nan                     # the command exists in the test only
    m_true = X @ C_ms
    m_meas = m_true + nz.v_sd * rng.standard_normal(n)
    q_w = X[:, 5]
    # EMG: activation -> excitation -> raw EMG (+ heartbeat) -> cleaned -> SRE -> q_e
    card = emg.cardiac_signal(n, fs, rng) if cardiac else None
    raw = emg.synthesize_emg(excitation_of(subject, a), fs, rng,
                             gain_v=np.asarray(subject.emg_gain_v),
                             baseline_v=subject.baseline_v, cardiac=card,
                             crossfeed=np.asarray(subject.crossfeed) if cardiac else None)
    clean = emg.remove_cardiac(raw, card, fs) if cardiac else raw
    sre = emg.smoothed_rectified(clean, fs)
    if ideal_q_e:
        q_e = q_ideal * subject.K_q * isometric_gain(arm) / arm.m_max
    else:
        assert calibration is not None  # made above when none was given
        q_e = calibration.apply(sre)
    score_idx = [emg.CHANNELS.index(c) for c in emg.SCORE_CHANNELS]
    base = emg.base_level(sre[:i0, score_idx], fs)
    score = np.zeros(n)
    score[i0:] = emg.ErrorScore(base, fs).step(sre[i0:, score_idx])
    return TestRecord(timeline.t(), x_cmd, X[:, 3], m_meas, m_true, q_c + q_w, q_w, q_c, a,
                      q_e, raw, card if card is not None else np.zeros(n), sre, score,
                      timeline, spec,
                      subject)
