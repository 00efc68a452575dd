"""Roll-tracking experiment (SPEC A6) as data-driven cores, one per node, and their wiring.

Each core owns one node's model and state. It is fed records (numpy arrays in the
``nms_msgs_py`` layouts) and returns the records it can now produce, as (topic, record)
pairs. A node is a thin shell around its core; :func:`simulate` wires the same cores
in-process into the reference simulation. Both compute exactly the same numbers.

Coupling (why the split costs no accuracy): every signal crossing a node boundary inside a
step travels as its four RK4 stage values, and the stick advertises its servo model so the
arm plant integrates the stiff stick-skin-arm coupling as one RK4 step; signals crossing a
delay are interpolated (cubic Hermite) from history. Per tick only stick <-> arm is a tight
exchange; the pilot runs up to dt_p and the controller up to dt_n ahead.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
import math

import numpy as np

from nms_msgs_py import ARM_STATE, CONTROLLER_STATE, CORE_NODES, PILOT_COMMAND, STICK_STATE
from nms_nodes.errors import SequenceError
from nms_nodes.science.history import HermiteHistory
from nms_nodes.science.linear import Rk4Map, STAGE_C, StateSpace, StepMap
from nms_nodes.science.models import (ADMITTANCE, arm_stick_ss, controller_ss, pilot_ss,
                                      roll_ss, ServoModel, stick_ss)
from nms_nodes.science.multisine import Multisine
from nms_nodes.science.params import (ArmParams, ControllerParams, PilotParams, RollParams,
                                      StickParams, Subject)

__all__ = ['ACCEL_LIMIT', 'ARM_T', 'ArmCore', 'block_sizes', 'Blocker', 'CMD_T', 'ControllerCore',
           'Cores', 'CTRL_T', 'DISP_T', 'lead_ticks', 'make_cores', 'MOMENT_LIMIT',
           'MOMENT_RATE_LIMIT', 'PilotCore', 'POSITION_LIMIT', 'RunSpec', 'SAFE_STATE', 'simulate',
           'StageSignal', 'STICK_T', 'StickCore', 'VELOCITY_LIMIT']

STICK_T, ARM_T, CTRL_T = '/nms/stick/state', '/nms/arm/state', '/nms/controller/state'
CMD_T, DISP_T = '/nms/pilot/command', '/nms/display/state'

POSITION_LIMIT, VELOCITY_LIMIT, MOMENT_LIMIT, ACCEL_LIMIT, MOMENT_RATE_LIMIT = 1, 2, 4, 8, 16
SAFE_STATE = 32  # status flag: the servo holds (safe state), the pilot moment is ignored


class StageSignal:
    """Values of a signal of time (s) at the RK4 stage times (k + c) h of tick k.

    Computed in blocks of ticks on demand: a table for the whole run would cost start-up
    time and memory in proportion to its length, spent inside a callback while supervision
    waits. The block is short because it is computed inside one tick (a long block made a
    missed real-time cycle once per block; figures in bench/results.md). ``fn=None`` is a
    zero signal.
    """

    BLOCK = 128

    def __init__(self, fn, h: float):
        self.fn, self.h = fn, h
        self._start, self._rows = 0, np.zeros((0, 4))

    def __getitem__(self, k: int) -> np.ndarray:
        i = k - self._start
        if not 0 <= i < len(self._rows):
            self._start = k - k % self.BLOCK
            t = (np.arange(self._start, self._start + self.BLOCK)[:, None]
                 + np.array(STAGE_C)[None, :]) * self.h
            self._rows = (np.zeros_like(t) if self.fn is None
                          else np.asarray(self.fn(t), dtype=float).reshape(t.shape))
            i = k - self._start
        return self._rows[i]


def lead_ticks(delay_s: float, h: float) -> int:
    """Ticks by which a core behind a pure delay runs ahead of the input it delays: output k
    needs input records up to k - lead (the last stage of step k reads the input at
    (k + 1) h - delay). ``delay_s / h`` is the cores' own expression for the lag."""
    return max(0, math.floor(delay_s / h) - 1)


def block_sizes(dt_n: float, dt_p: float, h: float, max_block: int) -> dict[str, int]:
    """Records per message for each topic, at most ``max_block``, such that no cycle of the
    graph waits for a record held back in an unfinished block.

    The stick and the arm form a loop with no delay: one record per message. The controller
    (neural delay dt_n) holds back at most B_c - 1 records on the arm -> controller -> arm
    cycle; the pilot's hold-back B_p - 1 and the controller's share the stick -> pilot ->
    controller -> arm -> stick cycle. Sufficient for no wait (worst case, both hold-backs
    full): B_c <= lead_c and B_c + B_p <= lead_p + 2 (the tests show the first is tight).
    Each block takes at most half its lead, so the other half stays as slack that absorbs
    scheduling delays in real time. The display state feeds no cycle.
    """
    lead_c, lead_p = lead_ticks(dt_n, h), lead_ticks(dt_p, h)
    b_c = max(1, min(max_block, lead_c // 2, lead_p // 2))
    b_p = max(1, min(max_block, (lead_p + 2 - b_c) // 2))
    return {STICK_T: 1, ARM_T: 1, CTRL_T: b_c, CMD_T: b_p, DISP_T: max_block}


class Blocker:
    """Groups a run's outgoing records into the messages they go out in: a topic's records
    are held until ``sizes[topic]`` (default 1) are there or the topic's last record of the
    run is; the nodes and :func:`simulate` share this rule."""

    def __init__(self, sizes: dict[str, int], n_ticks: int,
                 planned: dict[str, int] | None = None):
        from nms_msgs_py import topic_by_name
        self.sizes, self.n_ticks, self._topic = sizes, n_ticks, topic_by_name
        self._held: dict[str, list] = {}
        # records of the run by topic; default: the contract's count for n_ticks
        self._last: dict[str, int] = {tp: n - 1 for tp, n in (planned or {}).items()}

    def add(self, topic: str, rec: np.ndarray) -> list[np.ndarray]:
        """Hold ``rec``; returns the records to send now (none, or a whole block)."""
        last = self._last.get(topic)
        if last is None:
            last = self._last[topic] = self._topic(topic).records_per_run(self.n_ticks) - 1
        held = self._held.setdefault(topic, [])
        held.append(rec)
        if len(held) < self.sizes.get(topic, 1) and int(rec[0]) != last:
            return []
        self._held[topic] = []
        return held

    def drain(self, topic: str) -> list[np.ndarray]:
        """The records of ``topic`` held for an unfinished block, released now (a run
        that stops)."""
        return self._held.pop(topic, [])


def _expect(topic: str, rec: np.ndarray, expected: int) -> int:
    k = int(rec[0])
    if k != expected:
        raise SequenceError(f'{topic}: got tick {k}, expected {expected}')
    return k


@dataclass(frozen=True)
class RunSpec:
    """One run: ticks, step, seed and the disturbances (None: off)."""

    n_ticks: int
    h: float = 1.0 / 500.0
    seed: int = 0
    i_1: Multisine | None = None
    i_2: Multisine | None = None

    def rng(self, stream: int) -> np.random.Generator:
        return np.random.Generator(np.random.PCG64(np.random.SeedSequence([self.seed, stream])))


class StickCore:
    """Stick servo (SPEC A1): admittance or position mode, with limits.

    In admittance mode the exogenous servo input u is the disturbance moment i_1; in
    position mode it is the commanded position (``x_cmd``, a function of time).
    """

    inputs = (ARM_T,)
    #: the step's integrator; the arm plant's must be the same (SPEC A6: RK4)
    stepper: Callable[[StateSpace, float], StepMap] = Rk4Map

    def __init__(self, stick: StickParams, run: RunSpec, mode: int = ADMITTANCE,
                 x_cmd=None):
        self.p, self.run, self.mode = stick, run, mode
        self.servo = ServoModel.of(stick, mode)
        self.step_map = self.stepper(stick_ss(self.servo), run.h)  # y = x: stages are states
        self.i1 = StageSignal(run.i_1, run.h)
        if mode == ADMITTANCE:
            self.u = self.i1
        else:
            if x_cmd is None:
                raise ValueError('position mode needs x_cmd')
            self.u = StageSignal(x_cmd, run.h)
        self.x = np.zeros(2)
        self.k = 0
        self.xs_prev = np.zeros(4)
        self.status = 0
        self.limit_events = 0
        self.safe_state = False
        self.m_last = None

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def safe(self) -> None:
        """Safe state: no disturbance, no moment from the pilot, the stick braked to rest on
        a critically damped position hold at where it is (a real servo's safe mode)."""
        hold = ServoModel.of(self.p, 1)
        self.servo = ServoModel(hold.a0, hold.a1, 0.0, hold.b_u)
        self.step_map = self.stepper(stick_ss(self.servo), self.run.h)
        x_hold = float(self.x[0])
        self.u = StageSignal(lambda t: np.full_like(t, x_hold), self.run.h)
        self.i1 = StageSignal(None, self.run.h)
        self.safe_state = True

    def hold_step(self) -> np.ndarray:
        """One step in the safe state (no pilot moment); returns the new state."""
        self.status = 0
        x, xs = self.step_map(self.x, np.column_stack((np.zeros(4), self.u[self.k])))
        self.x = self._limit(x)
        self.xs_prev = xs[:, 0]
        return self.x

    def safe_record(self) -> np.ndarray:
        """The record of the current state (tick k), flagged as in the safe state."""
        return self._record()

    def safe_step(self) -> np.ndarray:
        """One step of the safe state on the wire: the record of tick k + 1."""
        self.hold_step()
        self.k += 1
        return self._record()

    def at_rest(self, tol_v: float = 1e-3, tol_x: float = 1e-5) -> bool:
        """Braked to rest on the position hold (rad/s, rad)."""
        return self.safe_state and abs(self.x[1]) < tol_v and \
            abs(self.x[0] - self.u[self.k][0]) < tol_x

    def _record(self) -> np.ndarray:
        k, s = self.k, self.servo
        return np.concatenate((
            [k, k * self.run.h, self.x[0], self.x[1], self.i1[k][0], self.mode,
             s.a0, s.a1, s.b_m, s.b_u], self.u[k], self.xs_prev,
            [self.status | (SAFE_STATE if self.safe_state else 0)]))

    def start(self):
        return [(STICK_T, self._record())]

    def offer(self, topic: str, rec: np.ndarray):
        _expect(topic, rec, self.k)
        ms = rec[ARM_STATE.slice('ms')]
        lim = self.p.moment_limit
        self.status = 0
        if np.any(np.abs(ms) > lim):
            ms = np.clip(ms, -lim, lim)
            self.status |= MOMENT_LIMIT
        # moment rate: no stage value further than rate * h from the last accepted moment
        dm = self.p.moment_rate_limit * self.run.h
        if self.m_last is not None and np.any(np.abs(ms - self.m_last) > dm):
            ms = np.clip(ms, self.m_last - dm, self.m_last + dm)
            self.status |= MOMENT_RATE_LIMIT
        self.m_last = ms[-1]
        u = np.column_stack((ms, self.u[self.k]))
        x, xs = self.step_map(self.x, u)
        self.x = self._limit(x)
        self.limit_events += self.status != 0
        self.xs_prev = xs[:, 0]
        self.k += 1
        return [(STICK_T, self._record())]

    def _limit(self, x: np.ndarray) -> np.ndarray:
        """The model's next state, kept inside the servo's envelope (end stops, velocity,
        acceleration); the arm re-synchronises from the published state.

        Inside the envelope the model's state stands. Otherwise the velocity is clipped to
        [v0 - a h, v0 + a h], to +-v_max and to the braking curve, and the position follows
        the clipped velocity (trapezoid). The braking curve is the largest speed towards a
        stop from which braking at a, in steps of h, comes to rest before the stop:
        v^2 / (2 a) + a h^2 / 8 <= distance left (the a h^2 / 8 covers the last partial
        step). Full braking keeps a state on the curve, so the stops are never hit and the
        acceleration limit holds everywhere.
        """
        xl, vl, al = self.p.position_limit, self.p.velocity_limit, self.p.acceleration_limit
        h = self.run.h
        x0, v0 = float(self.x[0]), float(self.x[1])
        xm, vm = float(x[0]), float(x[1])
        lo, hi = max(v0 - al * h, -vl), min(v0 + al * h, vl)
        margin = al * h * h / 8.0
        inside = (lo <= vm <= hi and abs(xm) <= xl
                  and vm * vm / (2.0 * al) + margin <= xl - xm * math.copysign(1.0, vm))
        if inside:
            return x

        # braking curve for the trapezoid position x0 + (v0 + v) h / 2, both directions
        def v_brake(dist):  # largest v >= 0 with v^2 / (2 a) + v h / 2 <= dist
            return al * (math.sqrt(0.25 * h * h + 2.0 * max(dist, 0.0) / al) - 0.5 * h)

        up = v_brake(xl - x0 - 0.5 * v0 * h - margin)
        down = -v_brake(xl + x0 + 0.5 * v0 * h - margin)
        v = min(max(vm, lo), hi)
        if v != vm:
            self.status |= ACCEL_LIMIT if abs(vm - v0) > al * h else VELOCITY_LIMIT
        vb = min(max(v, down), up)  # the end stops come first
        if vb != v:
            self.status |= POSITION_LIMIT
        xn = x0 + 0.5 * (v0 + vb) * h
        if abs(xn) > xl:  # only from a state that started outside the envelope
            xn, vb = math.copysign(xl, xn), 0.0
            self.status |= POSITION_LIMIT
        if not self.status & (ACCEL_LIMIT | VELOCITY_LIMIT | POSITION_LIMIT):
            self.status |= POSITION_LIMIT  # the model's position was past the curve
        return np.array([xn, vb])


class ArmCore:
    """Arm hardware plant (SPEC A2), integrated together with the advertised stick model."""

    inputs = (STICK_T, CTRL_T)
    qm_slice = CONTROLLER_STATE.slice('qm')  # the activation's stage values in its input
    #: the step's integrator; the stick servo's must be the same (SPEC A6: RK4)
    stepper: Callable[[StateSpace, float], StepMap] = Rk4Map

    def __init__(self, arm: ArmParams, run: RunSpec):
        self.p, self.run = arm, run
        self.ctrl_topic = CTRL_T
        self.x = np.zeros(3)
        self.k = 0
        self.stick: deque = deque()
        self.ctrl: deque = deque()
        self._n_stick = self._n_ctrl = 0
        self._ss_cache: dict = {}

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def _ss(self, servo: ServoModel):
        ss = self._ss_cache.get(servo)
        if ss is None:
            ss = self._ss_cache[servo] = self.stepper(arm_stick_ss(self.p, servo),
                                                      self.run.h)
        return ss

    def offer(self, topic: str, rec: np.ndarray):
        if topic == STICK_T:
            _expect(topic, rec, self._n_stick)
            self._n_stick += 1
            self.stick.append(rec)
        elif topic == self.ctrl_topic:
            _expect(topic, rec, self._n_ctrl)
            self._n_ctrl += 1
            self.ctrl.append(rec)
        out = []
        while self.stick and self.ctrl and not self.done:
            out.append((ARM_T, self._step(self.stick.popleft(), self.ctrl.popleft())))
        return out

    def _step(self, srec: np.ndarray, crec: np.ndarray) -> np.ndarray:
        S = STICK_STATE.index
        servo = ServoModel(srec[S['a0']], srec[S['a1']], srec[S['b_m']], srec[S['b_u']])
        x5 = np.concatenate((self.x, srec[S['x_s']:S['xd_s'] + 1]))
        u = np.column_stack((crec[self.qm_slice], np.zeros(4),
                             srec[STICK_STATE.slice('u')]))
        x5n, y = self._ss(servo)(x5, u)
        k = self.k
        rec = np.concatenate(([k, k * self.run.h, self.x[1], self.x[2], self.x[0], y[0, 0]],
                              y[:, 0]))
        self.x = x5n[:3]  # the stick's part is the servo's to integrate
        self.k += 1
        return rec


class ControllerCore:
    """Neuromuscular controller (SPEC A3) with internal model and delayed neural feedback."""

    inputs = (CMD_T, ARM_T)

    def __init__(self, ctrl: ControllerParams, arm: ArmParams, stick: StickParams,
                 run: RunSpec, motor_noise_std: float = 0.0):
        self.p, self.run = ctrl, run
        self.step_map = Rk4Map(controller_ss(ctrl, arm, ServoModel.of(stick, ADMITTANCE)),
                               run.h)
        n = run.n_ticks + 1
        self.arm_hist = HermiteHistory(n, 1, run.h)   # x_l
        self.own_hist = HermiteHistory(n, 1, run.h)   # x_li
        self.lag = ctrl.dt_n / run.h
        self.noise = motor_noise_std * run.rng(2).standard_normal(n)
        self.x = np.zeros(7)
        self.k = 0
        self.cmd: deque = deque()
        self._n_cmd = 0

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks

    def offer(self, topic: str, rec: np.ndarray):
        if topic == CMD_T:
            _expect(topic, rec, self._n_cmd)
            self._n_cmd += 1
            self.cmd.append(rec)
        else:
            A = ARM_STATE.index
            _expect(topic, rec, self.arm_hist.count)
            self.arm_hist.push(int(rec[0]), rec[A['x_l']], rec[A['xd_l']])
        out = []
        while (self.cmd and not self.done
               and self.arm_hist.count > HermiteHistory.needed(self.k + 1 - self.lag)):
            out.append((CTRL_T, self._step(self.cmd.popleft())))
        return out

    def _step(self, cmd: np.ndarray) -> np.ndarray:
        k, x = self.k, self.x
        self.own_hist.push(k, x[1], x[2])
        u = np.empty((4, 3))
        for i, c in enumerate(STAGE_C):
            q = k + c - self.lag
            u[i, 1] = self.own_hist.at1(q)[0] - self.arm_hist.at1(q)[0]
        u[:, 0] = cmd[PILOT_COMMAND.slice('xt')]
        u[:, 2] = self.noise[k]
        self.x, y = self.step_map(x, u)
        self.k += 1
        return np.concatenate(([k, k * self.run.h], y[0], y[:, 0]))


class PilotCore:
    """Pilot (McRuer-Jex, remnant) and the controlled roll system with its display error.

    ``pilot=None``: a person is the pilot (they see the display and move the stick): the
    roll system and its display state only, no pilot command."""

    inputs = (STICK_T,)

    def __init__(self, pilot: PilotParams | None, roll: RollParams, run: RunSpec):
        self.p, self.run = pilot, run
        self.roll_map = Rk4Map(roll_ss(roll), run.h)
        n, h = run.n_ticks + 1, run.h
        self.i2 = StageSignal(run.i_2, h)
        self.j = 0              # next display tick
        self.k = 0              # next command tick
        self.xr = np.zeros(2)   # roll [phi, phid]
        if pilot is None:
            self.k = run.n_ticks
            return
        self.pilot_map = Rk4Map(pilot_ss(pilot, run.h), run.h)
        self.noise = run.rng(1).standard_normal(n)
        self.e_hist = HermiteHistory(n, 1, h)
        self.lag = pilot.dt_p / h
        self.xp = np.zeros(2)   # pilot [z_p, r]

    @property
    def done(self) -> bool:
        return self.k >= self.run.n_ticks and self.j > self.run.n_ticks

    @property
    def tick(self) -> int:
        """Progress: the next command (the roll system's display with a person)."""
        return self.j if self.p is None else self.k

    def start(self):
        return self._commands()

    def offer(self, topic: str, rec: np.ndarray):
        j = _expect(topic, rec, self.j)
        if j > 0:
            u = np.column_stack((rec[STICK_STATE.slice('xs')], self.i2[j - 1]))
            self.xr, _ = self.roll_map(self.xr, u)
        phi, phid = self.xr
        self.j += 1
        if self.p is None:
            return [(DISP_T, np.array([j, j * self.run.h, phi, phid, -phi, self.i2[j][0]]))]
        self.e_hist.push(j, -phi, -phid)
        out = [(DISP_T, np.array([j, j * self.run.h, phi, phid, -phi, self.i2[j][0]]))]
        return out + self._commands()

    def _commands(self):
        out: list = []
        while (self.k < self.run.n_ticks
               and self.e_hist.count > HermiteHistory.needed(self.k + 1 - self.lag)):
            k = self.k
            u = np.empty((4, 3))
            for i, c in enumerate(STAGE_C):
                u[i, 0], u[i, 1] = self.e_hist.at1(k + c - self.lag)
            u[:, 2] = self.noise[k]
            self.xp, y = self.pilot_map(self.xp, u)
            self.k += 1
            out.append((CMD_T, np.concatenate(([k, k * self.run.h], y[0], y[:, 0]))))
        return out


@dataclass
class Cores:
    """The four cores of one roll-tracking run, by node name."""

    stick_servo: StickCore
    arm_plant: ArmCore
    nms_controller: ControllerCore
    pilot_display: PilotCore
    consumers: dict = field(default_factory=dict)

    def __post_init__(self):
        for name in CORE_NODES:
            for tp in getattr(self, name).inputs:
                self.consumers.setdefault(tp, []).append(getattr(self, name))


def make_cores(subject: Subject, stick: StickParams, run: RunSpec,
               roll: RollParams = RollParams()) -> Cores:
    """Cores for one run; the controller's internal model uses the configured stick."""
    return Cores(
        StickCore(stick, run),
        ArmCore(subject.arm, run),
        ControllerCore(subject.controller, subject.arm, stick, run,
                       subject.pilot.motor_noise),
        PilotCore(subject.pilot, roll, run),
    )


def simulate(cores: Cores, blocks: dict[str, int] | None = None) -> dict[str, np.ndarray]:
    """In-process reference simulation: deliver records between cores until all are done.

    ``blocks`` ({topic: n}) delivers a topic's records n at a time, as the nodes publish
    them (a block also ends with the topic's last record); a wiring or block rule that
    would make the graph wait forever raises RuntimeError. Returns {topic: (n_records,
    layout size) array} in publication order.
    """
    blocker = Blocker(blocks or {}, cores.stick_servo.run.n_ticks)
    queue: deque = deque()

    def emit(out):
        for topic, rec in out:
            queue.extend((topic, r) for r in blocker.add(topic, rec))

    emit(cores.stick_servo.start() + cores.pilot_display.start())
    recs: dict[str, list] = {}
    while queue:
        topic, rec = queue.popleft()
        recs.setdefault(topic, []).append(rec)
        for core in cores.consumers.get(topic, ()):
            emit(core.offer(topic, rec))
    if not all(getattr(cores, n).done for n in CORE_NODES):
        raise RuntimeError('reference simulation stalled')  # a wiring error, never data
    return {tp: np.array(v) for tp, v in recs.items()}
