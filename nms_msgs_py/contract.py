"""Topic and record definitions (see the package docstring for the wire format)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

__all__ = ['ALL_DATA_TOPICS', 'ALL_NODE_NAMES', 'ARM_STATE', 'CONTROL_TOPIC', 'CONTROLLER_STATE',
           'CORE_NODES', 'DATA_QOS', 'DATA_TOPICS', 'DISPLAY_FRAMES', 'DISPLAY_FRAMES_TOPIC',
           'DISPLAY_STATE', 'EXPERIMENTER_TOPIC', 'graph_for', 'PERSON_INPUT',
           'PERSON_INPUT_TOPIC', 'PersonRole', 'EMG_ENVELOPE', 'EMG_RAW',
           'EMG_SLOTS', 'estop_socket', 'ESTOP_TOPIC', 'export_columns', 'EXPORT_COLUMNS', 'Field',
           'FLOAT64_MULTI_ARRAY', 'GRAPHS', 'GraphSpec', 'HW_CORE_NODES', 'HW_EXPORT_COLUMNS',
           'HW_TOPICS', 'LIMB_ACTUATORS', 'LIMB_CORE_NODES', 'LIMB_DECIMATION', 'LIMB_EMG_ADC',
           'LIMB_KINDS', 'LIMB_PHASES', 'LIMB_SUBJECT_STATE', 'LIMB_TASK_STATE', 'LIMB_TOPICS',
           'Layout', 'LAYOUTS', 'LOCKSTEP_WINDOW', 'LOOP_NODES', 'NODE_NAMES',
           'PERTURBATION_STATE', 'PILOT_COMMAND', 'QosSpec', 'RECORDER_PROGRESS_TOPIC',
           'STATUS_TOPIC', 'STICK_STATE', 'STRING', 'SUBJECT_STATE', 'Topic', 'topic_by_name',
           'TOPICS', 'VIEWER_QOS']

FLOAT64_MULTI_ARRAY = 'std_msgs/msg/Float64MultiArray'

#: The node processes of the roll-tracking graph (SPEC A6), in start order. CORE_NODES run
#: a science core each; the recorder writes every topic. The one list every layer uses.
CORE_NODES = ('stick_servo', 'arm_plant', 'nms_controller', 'pilot_display')
NODE_NAMES = CORE_NODES + ('recorder',)
#: The two ends of the sample-accurate stick-arm exchange (no delay between them).
LOOP_NODES = ('stick_servo', 'arm_plant')
STRING = 'std_msgs/msg/String'


@dataclass(frozen=True)
class Field:
    """One double in a record: name, SI unit and meaning."""

    name: str
    unit: str
    doc: str


@dataclass(frozen=True)
class Layout:
    """Ordered fields of a record; ``label`` goes into ``layout.dim[0].label``."""

    label: str
    fields: tuple[Field, ...]
    doc: str = ''
    index: dict[str, int] = field(init=False, repr=False, compare=False)
    _slices: dict[str, slice] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        names = [f.name for f in self.fields]
        if len(set(names)) != len(names):
            raise ValueError(f'duplicate field names in layout {self.label}')
        if names[:2] != ['tick', 't']:
            raise ValueError(f'layout {self.label} must start with tick, t')
        object.__setattr__(self, 'index', {n: i for i, n in enumerate(names)})
        object.__setattr__(self, '_slices', {})

    @property
    def size(self) -> int:
        return len(self.fields)

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.fields)

    def slice(self, prefix: str) -> slice:
        """Slice of the consecutive fields ``prefix1..prefixN`` (RK4 stage values)."""
        cached = self._slices.get(prefix)
        if cached is not None:
            return cached
        idx = [i for i, f in enumerate(self.fields) if f.name.rstrip('1234') == prefix
               and f.name != prefix and f.name[len(prefix):].isdigit()]
        if not idx or idx != list(range(idx[0], idx[-1] + 1)):
            raise KeyError(f'no stage block {prefix!r} in {self.label}')
        self._slices[prefix] = slice(idx[0], idx[-1] + 1)
        return self._slices[prefix]


def _head():
    return (Field('tick', '1', 'sample counter k; the record describes t = k dt'),
            Field('t', 's', 'sample time k dt of the run (simulation time)'))


def _stages(prefix: str, unit: str, what: str, step: str):
    # RK4 stage values c = 0, 1/2, 1/2, 1 of a step: exchanging them makes the split graph
    # compute exactly the coupled (monolithic) RK4 step, see nms_nodes.science.linear.
    return tuple(Field(f'{prefix}{i}', unit, f'{what} at RK4 stage {i} of {step}')
                 for i in range(1, 5))


STICK_STATE = Layout('nms/stick_state/1', _head() + (
    Field('x_s', 'rad', 'stick position as lower-arm rotation about the elbow'),
    Field('xd_s', 'rad/s', 'stick velocity'),
    Field('i_1', 'Nm', 'disturbance moment on the stick, m_ws'),
    Field('mode', '1', 'servo mode: 0 admittance, 1 position'),
    Field('a0', '1/s^2', 'advertised servo model xdd = a0 x + a1 xd + b_m m_s + b_u u'),
    Field('a1', '1/s', 'advertised servo model, velocity coefficient'),
    Field('b_m', '1/(kg m^2)', 'advertised servo model, pilot-moment coefficient'),
    Field('b_u', 'varies', 'advertised servo model, exogenous-input coefficient'),
) + _stages('u', 'Nm | rad', 'exogenous servo input (i_1 or x_cmd)', 'step k')
  + _stages('xs', 'rad', 'stick position', 'step k-1 (for the controlled system)') + (
    Field('status', '1', 'bit flags: 1 position, 2 velocity, 4 moment, 8 acceleration, '
                             '16 moment-rate limit; 32 safe state (servo holds, pilot '
                             'moment ignored)'),
), doc='Published by stick_servo once per tick k, before step k.')

ARM_STATE = Layout('nms/arm_state/1', _head() + (
    Field('x_l', 'rad', 'limb position'),
    Field('xd_l', 'rad/s', 'limb velocity'),
    Field('x_m', 'rad', 'contractile/series-element junction position'),
    Field('m_s', 'Nm', 'moment of the pilot on the stick at t'),
) + _stages('ms', 'Nm', 'pilot moment on the stick', 'step k'),
    doc='Published by arm_plant after computing step k from stick state k.')

CONTROLLER_STATE = Layout('nms/controller_state/1', _head() + (
    Field('q_m', '1', 'muscle activation command q_f + q_n'),
    Field('q_f', '1', 'feedforward activation from the internal model loop'),
    Field('q_n', '1', 'neural feedback activation'),
    Field('x_li', 'rad', 'limb position predicted by the internal model'),
    Field('xd_li', 'rad/s', 'predicted limb velocity'),
) + _stages('qm', '1', 'activation command', 'step k'),
    doc='Published by nms_controller for step k (runs ahead of the arm by dt_n).')

PILOT_COMMAND = Layout('nms/pilot_command/1', _head() + (
    Field('x_t', 'rad', 'intended limb position (pilot output, remnant included)'),
    Field('r', 'rad', 'remnant part of x_t'),
) + _stages('xt', 'rad', 'intended limb position', 'step k'),
    doc='Published by pilot_display for step k (runs ahead of the stick by dt_p).')

DISPLAY_STATE = Layout('nms/display_state/1', _head() + (
    Field('phi', 'rad', 'roll angle of the controlled system'),
    Field('phid', 'rad/s', 'roll rate'),
    Field('e', 'rad', 'displayed error u_p = -phi (target wings level)'),
    Field('i_2', 'rad', 'disturbance at the controlled-system input'),
), doc='Published by pilot_display for tick k once the stick has reached t_k.')

# --- stick-perturbation experiment (SPEC A5) -------------------------------------------------
#: EMG channels a record carries (names are the emg_acquisition node's ``channels``
#: parameter; unused slots are NaN), then the cardiac channel.
EMG_SLOTS = 7

SUBJECT_STATE = Layout('nms/subject_state/1', _head() + (
    Field('q_m', '1', 'muscle activation driving the arm, q_c + q_w (moment / m_max)'),
    Field('q_c', '1', 'activation part the EMG sees: K_q / (1 + tau_q s) of its envelope'),
    Field('q_w', '1', 'coloured activation noise the EMG does not see (SPEC A5 w)'),
    Field('a', '1', 'signed muscle activation (+ medial rotators): drives the EMG'),
) + _stages('qm', '1', 'activation command', 'step k'),
    doc='Published by nms_controller (the model subject holding an offset force) for step '
        'k, ahead of the arm.')

PERTURBATION_STATE = Layout('nms/perturbation_state/1', _head() + (
    Field('phase', '1', '0 run-in, 1 test signal, 2 run-out, 3 isometric calibration hold'),
    Field('x_cmd', 'rad', 'commanded stick position in the test signal (NaN outside it)'),
    Field('m_meas', 'Nm', "moment on the stick as the servo's force sensor measures it at "
                          't (m_s plus sensor noise v)'),
    Field('test', '1', 'index of the test in the session (its place in the run order), or '
                       'of the calibration hold'),
    Field('offset_force', 'N', 'offset force at the grip the subject pushes (+ left)'),
    Field('signal', '1', '+1 the test signal, -1 its mirror image, 0 none (calibration)'),
    Field('repetition', '1', 'repetition of this offset force and signal (0-based)'),
    Field('target_moment', 'Nm', 'moment the subject is asked to hold (offset force x lever)'),
), doc='Published by stick_servo in the stick-perturbation experiment after step k: the '
       'protocol state and the force sensor of tick k.')

EMG_RAW = Layout('nms/emg_raw/1', (
    Field('tick', '1', 'raw EMG sample counter n; the sample describes t = n / raw rate'),
    Field('t', 's', 'sample time of the run (simulation time, or the amplifier clock mapped '
                    'onto it)'),
) + tuple(Field(f'emg{i}', 'V', f'raw EMG of channel {i} (named by the node parameter '
                                'channels; NaN if unused)') for i in range(1, EMG_SLOTS + 1))
  + (Field('cardiac', 'V', 'cardiac channel (ECG lead) for cross-feed removal'),),
    doc='Published by emg_acquisition at the raw rate (an integer multiple of the servo '
        'rate), in blocks.')

EMG_ENVELOPE = Layout('nms/emg_envelope/1', _head() + tuple(
    Field(f'sre{i}', 'V', f'smoothed rectified EMG of channel {i} at tick k')
    for i in range(1, EMG_SLOTS + 1)) + (
    Field('score', '1', "the subject's activation error bar (SPEC A5), fraction of full "
                        'deflection; 0 before the test signal'),
), doc='Published by emg_acquisition once per servo tick (online envelope, no cardiac '
       'removal: that needs the whole beat; the identification removes it offline).')

# --- the virtual-limb study (Study B) -------------------------------------------------------
#: Samples of raw EMG per 75 Hz frame in the virtual-limb study's subject record (the raw
#: rate is 20 x 75 = 1500 Hz, SPEC B2 [choice]).
LIMB_DECIMATION = 20
#: Codes of the task record's ``phase`` (the trial logic of SPEC B4, then the calibration's
#: segments of B2, then the end of the session).
LIMB_PHASES = ('ready', 'active', 'moving', 'feedback', 'void', 'done', 'pause', 'rest',
               'mvc', 'end')
#: Codes of ``actuator`` and ``kind``.
LIMB_ACTUATORS = ('muscle', 'force_generator')
LIMB_KINDS = ('standard', 'near', 'far', 'switch')

LIMB_TASK_STATE = Layout('nms/limb_task_state/1', _head() + (
    Field('ts', 's', 'session time of the trials (negative in the calibration before them)'),
    Field('trial', '1', 'index of the scheduled trial (-1 in the calibration)'),
    Field('block', '1', 'block of the trial (1-based; 0 in the calibration)'),
    Field('kind', '1', 'trial kind: 0 standard, 1 near, 2 far, 3 switch (-1 calibration)'),
    Field('target', 'rad', 'target angle of the trial'),
    Field('actuator', '1', 'actuator in the loop: 0 muscle, 1 force generator'),
    Field('phase', '1', 'phase: 0 ready, 1 active, 2 moving, 3 feedback, 4 void, 5 done, '
                        '6 pause, 7 rest, 8 mvc (calibration), 9 end of session'),
    Field('theta', 'rad', 'limb angle at the frame'),
    Field('omega', 'rad/s', 'limb angular velocity'),
    Field('excitation', '1', 'excitation driving the plant from this frame to the next'),
    Field('femg', 'V', 'ADC envelope sample at the end of the previous frame'),
    Field('activation', '1', 'actuator activation'),
    Field('force', 'N', 'actuator force'),
    Field('l_ce', 'm', 'contractile-element length (NaN for the force generator)'),
    Field('v_ce', 'm/s', 'contractile-element velocity (NaN for the force generator)'),
    Field('hold', '1', '1: the plant holds the limb over the next frame (safe state)'),
    Field('target_green', '1', '1: the target circle is green (limb within tolerance)'),
    Field('sounds', '1', 'bit flags of sounds started at this frame: 1 ding, 2 buzz, '
                         '4 applause'),
    Field('best_time', 's', 'best successful movement time so far (NaN: none)'),
    Field('result', '1', '1: a trial result became known at this frame (fields below)'),
    Field('voided', '1', '1: the trial was voided'),
    Field('void_reason', '1', 'void reason: 0 none, 1 no movement, 2 no stop, 3 stopped '
                              'from outside (EMG lost, abort)'),
    Field('t_free', 's', 'result: session time the limb was freed'),
    Field('t_left', 's', 'result: left the start circle'),
    Field('t_stop', 's', 'result: start of the still window'),
    Field('t_detect', 's', 'result: stop detected'),
    Field('movement_time', 's', 'result: t_stop - t_left'),
    Field('theta_end', 'rad', 'result: limb angle at t_stop'),
    Field('theta_detect', 'rad', 'result: limb angle at t_detect'),
    Field('error', 'rad', 'result: theta_end - target'),
    Field('success', '1', 'result: |error| within the target tolerance'),
    Field('new_best', '1', 'result: a new best successful time'),
), doc='Published by virtual_limb_task once per 75 Hz frame k, before frame k (the display '
       'state and the plant).')

LIMB_SUBJECT_STATE = Layout('nms/limb_subject_state/1', _head() + tuple(
    Field(f'u{i}', '1', f'excitation at raw sample {i} of the frame')
    for i in range(1, LIMB_DECIMATION + 1)) + (
    Field('planned', '1', "1: the subject has planned the trial's primary movement"),
    Field('gain_belief', 'Nm', 'believed actuator gain of the plan'),
    Field('onset', 's', 'session time the primary burst starts'),
    Field('amplitude', '1', 'primary burst amplitude'),
    Field('duration', 's', 'primary burst duration'),
    Field('corrected', '1', '1: the subject decided on a corrective submovement (ground '
                            'truth for the detector)'),
    Field('t_decision', 's', 'when it decided to correct'),
    Field('theta_predicted', 'rad', 'where it predicted the limb would stop'),
    Field('correction_onset', 's', 'session time the corrective burst starts'),
), doc='Published by nms_controller (the virtual-limb model subject) for frame k: its '
       'excitation over the frame, and its own record of what it planned and corrected.')

LIMB_EMG_ADC = Layout('nms/limb_emg_adc/1', _head() + (
    Field('femg', 'V', 'ADC sample of the EMG envelope at the end of frame k (SPEC B2)'),
), doc='Published by emg_acquisition in the virtual-limb study once per frame.')

# --- a person in the loop ------------------------------------------------------------------
PERSON_INPUT = Layout('nms/person_input/2', _head() + (
    Field('raw', '1', 'device axis deflection read for step k, -1 ... 1'),
    Field('value', 'Nm | rad', 'after dead band, gain and sign: the moment (moment mode) or '
                               'the commanded stick position (position mode)'),
    Field('m_s', 'Nm', 'pilot moment put on the simulated stick for step k'),
    Field('x_dev', 'rad', 'commanded stick position (position mode; NaN in moment mode)'),
    Field('buttons', '1', 'device buttons, bit mask'),
    Field('age_s', 's', 'age of the device sample used: since the reader thread took it '
                        'from SDL'),
), doc='Published by joystick for tick k, with the arm state it stands in for.')

DISPLAY_FRAMES = Layout('nms/display_frames/1', _head() + (
    Field('t_present', 's', "frame's presentation (the vsync after it was drawn), Unix time "
                            "on the display node's clock"),
    Field('t_draw', 's', 'start of the animation frame that drew it (Unix, node clock)'),
    Field('interval', 's', 'time since the previous frame was drawn'),
    Field('dropped', '1', 'frames missed before this one (interval / period - 1, rounded)'),
    Field('period', 's', 'frame period of the display'),
    Field('sample_tick', '1', 'tick of the newest topic sample the frame shows'),
    Field('stamp', 's', "that sample's time on the wall clock (Unix)"),
    Field('latency', 's', 't_present - stamp of the newest sample shown'),
    Field('latency_oldest', 's', 't_present - stamp of the oldest sample first shown now'),
    Field('n_new', '1', 'samples first on screen in this frame'),
    Field('n_late', '1', 'of them, later than two frame periods after their stamp'),
), doc='Published by display for every frame the subject display drew in a run '
       "(tick: the frame number in the run; t: t_present on the run's time axis).")

LAYOUTS = {lay.label: lay for lay in
           (STICK_STATE, ARM_STATE, CONTROLLER_STATE, PILOT_COMMAND, DISPLAY_STATE,
            SUBJECT_STATE, PERTURBATION_STATE, EMG_RAW, EMG_ENVELOPE, LIMB_TASK_STATE,
            LIMB_SUBJECT_STATE, LIMB_EMG_ADC, PERSON_INPUT, DISPLAY_FRAMES)}


@dataclass(frozen=True)
class QosSpec:
    """QoS as plain data; ``nms_nodes.nodes.qos.qos_profile`` makes the rclpy profile."""

    reliability: str = 'reliable'
    durability: str = 'volatile'
    depth: int = 4000


@dataclass(frozen=True)
class Topic:
    """A topic: name, wire type, record layout, QoS, publisher, consumers and rate."""

    name: str
    msg_type: str
    layout: Layout | None
    qos: QosSpec
    publisher: str
    consumers: tuple[str, ...]
    rate: str
    doc: str = ''
    final_record: bool = False  # also publishes the state after the last step (tick N)

    per_tick: int = 1  # records per servo tick (raw EMG: raw rate / servo rate, per run)

    def records_per_run(self, n_ticks: int, per_tick: int | None = None) -> int:
        n = n_ticks * (self.per_tick if per_tick is None else per_tick)
        return n + 1 if self.final_record else n


# Lock-step depth: the pilot runs up to dt_p / dt ticks ahead of the stick (dt_p <= 2 s)
# and KEEP_LAST drops when a reader falls behind, so depth must exceed the lead.
DATA_QOS = QosSpec(depth=4000)
# QoS by role: the loop's partners and the recorder take the data reliable (DATA_QOS);
# a viewer (the display node, its Foxglove bridge, ``nms topic echo``) takes it best effort,
# keep last, as ros2's demos do (the sensor-data profile). A reliable reader frozen for 5 s
# asked, when it woke, for the 2500 samples it had missed, and the stick's writer, busy
# repairing them, held the loop's publish for over a second (docs/safety.md); a best-effort
# reader costs a writer no acknowledgement and no repair.
VIEWER_QOS = QosSpec('best_effort', 'volatile', 100)

TOPICS = (
    Topic('/nms/stick/state', FLOAT64_MULTI_ARRAY, STICK_STATE, DATA_QOS, 'stick_servo',
          ('arm_plant', 'pilot_display'), 'servo rate (500 Hz)', STICK_STATE.doc, True),
    Topic('/nms/arm/state', FLOAT64_MULTI_ARRAY, ARM_STATE, DATA_QOS, 'arm_plant',
          ('stick_servo', 'nms_controller'), 'servo rate', ARM_STATE.doc),
    Topic('/nms/controller/state', FLOAT64_MULTI_ARRAY, CONTROLLER_STATE, DATA_QOS,
          'nms_controller', ('arm_plant',), 'servo rate', CONTROLLER_STATE.doc),
    Topic('/nms/pilot/command', FLOAT64_MULTI_ARRAY, PILOT_COMMAND, DATA_QOS,
          'pilot_display', ('nms_controller',), 'servo rate', PILOT_COMMAND.doc),
    Topic('/nms/display/state', FLOAT64_MULTI_ARRAY, DISPLAY_STATE, DATA_QOS,
          'pilot_display', (), 'servo rate', DISPLAY_STATE.doc, True),
)
DATA_TOPICS = TOPICS

#: The stick-perturbation experiment (SPEC A5): the stick in position mode during each test,
#: the model subject holding the offset force, its EMG acquired.
HW_CORE_NODES = ('stick_servo', 'arm_plant', 'nms_controller', 'emg_acquisition')
HW_TOPICS = (
    Topic('/nms/stick/state', FLOAT64_MULTI_ARRAY, STICK_STATE, DATA_QOS, 'stick_servo',
          ('arm_plant', 'nms_controller'), 'servo rate (500 Hz)', STICK_STATE.doc, True),
    Topic('/nms/arm/state', FLOAT64_MULTI_ARRAY, ARM_STATE, DATA_QOS, 'arm_plant',
          ('stick_servo',), 'servo rate', ARM_STATE.doc),
    Topic('/nms/subject/state', FLOAT64_MULTI_ARRAY, SUBJECT_STATE, DATA_QOS,
          'nms_controller', ('arm_plant', 'emg_acquisition'), 'servo rate',
          SUBJECT_STATE.doc),
    Topic('/nms/perturbation/state', FLOAT64_MULTI_ARRAY, PERTURBATION_STATE, DATA_QOS,
          'stick_servo', (), 'servo rate', PERTURBATION_STATE.doc),
    Topic('/nms/emg/raw', FLOAT64_MULTI_ARRAY, EMG_RAW, DATA_QOS, 'emg_acquisition', (),
          'raw EMG rate (1-2 kHz)', EMG_RAW.doc),
    Topic('/nms/emg/envelope', FLOAT64_MULTI_ARRAY, EMG_ENVELOPE, DATA_QOS,
          'emg_acquisition', (), 'servo rate', EMG_ENVELOPE.doc),
)


#: The virtual-limb study (Study B): the task, its model subject, the EMG; 75 Hz frames.
LIMB_CORE_NODES = ('virtual_limb_task', 'nms_controller', 'emg_acquisition')
LIMB_TOPICS = (
    Topic('/nms/limb/task', FLOAT64_MULTI_ARRAY, LIMB_TASK_STATE, DATA_QOS,
          'virtual_limb_task', ('nms_controller', 'emg_acquisition'), 'frame rate (75 Hz)',
          LIMB_TASK_STATE.doc,
          True),
    Topic('/nms/limb/subject', FLOAT64_MULTI_ARRAY, LIMB_SUBJECT_STATE, DATA_QOS,
          'nms_controller', ('emg_acquisition',), 'frame rate', LIMB_SUBJECT_STATE.doc),
    Topic('/nms/emg/raw', FLOAT64_MULTI_ARRAY, EMG_RAW, DATA_QOS, 'emg_acquisition', (),
          'raw EMG rate (1500 Hz)', EMG_RAW.doc),
    Topic('/nms/emg/adc', FLOAT64_MULTI_ARRAY, LIMB_EMG_ADC, DATA_QOS, 'emg_acquisition',
          ('virtual_limb_task',), 'frame rate', LIMB_EMG_ADC.doc),
)


#: The topics of a person's nodes: the joystick stands in for the arm (and the pilot model
#: and controller behind it); the display node reports every frame it drew.
PERSON_INPUT_TOPIC = Topic('/nms/person/input', FLOAT64_MULTI_ARRAY, PERSON_INPUT, DATA_QOS,
                           'joystick', (), 'servo rate', PERSON_INPUT.doc)
DISPLAY_FRAMES_TOPIC = Topic('/nms/display/frames', FLOAT64_MULTI_ARRAY, DISPLAY_FRAMES,
                             DATA_QOS, 'display', (), 'display refresh (60 Hz)',
                             DISPLAY_FRAMES.doc)


@dataclass(frozen=True)
class PersonRole:
    """What a person takes over in an experiment: the nodes not started, the node that
    brings the person's input in their place (None: the EMG amplifier, through the EMG node),
    the topics that go with the replaced nodes, and the subject display's view."""

    replaces: tuple[str, ...]
    input_node: str | None
    drops: tuple[str, ...]
    view: str
    role: str


@dataclass(frozen=True)
class GraphSpec:
    """One experiment's node graph: the nodes that run a core each (in start order) and the
    data topics between them; the recorder records them all. ``person``: the experiment with
    a person (``for_person``); ``display``: with the display node (``with_display``)."""

    experiment: str
    core_nodes: tuple[str, ...]
    topics: tuple[Topic, ...]
    person_role: PersonRole | None = None
    person: bool = False
    display: bool = False

    @property
    def pace_topic(self) -> str:
        """The pace-maker's topic (the first): its latest record is the graph's time, and
        it paces a real EMG source."""
        return self.topics[0].name

    @property
    def realtime_nodes(self) -> tuple[str, ...]:
        """The core nodes whose records another core node's step waits on (the pace-maker
        among them): in real time they run SCHED_FIFO. The others (the stick-perturbation
        test's EMG, which only the recorder and the display read) may fall behind a tick
        without the loop noticing, and run at normal priority."""
        waited = {tp.publisher for tp in self.topics
                  if any(c in self.core_nodes for c in tp.consumers)}
        return tuple(n for n in self.core_nodes if n in waited)

    @property
    def loop_partners(self) -> tuple[str, ...]:
        """The nodes the stick's loop closes through (the real-time nodes but the stick): in
        real time they may run in the stick's process, called in its tick
        (``process_layout``). None where the stick is not the pace-maker."""
        if self.core_nodes[0] != 'stick_servo':
            return ()
        return tuple(n for n in self.realtime_nodes if n != 'stick_servo')

    @property
    def node_names(self) -> tuple[str, ...]:
        return self.core_nodes + (('display',) if self.display else ()) + ('recorder',)

    def topic(self, name: str) -> Topic:
        for tp in self.topics:
            if tp.name == name:
                return tp
        raise KeyError(name)

    def for_person(self) -> GraphSpec:
        """The graph with a person in the role ``person_role`` names: its nodes replaced by
        the input node, whose topics take the replaced ones' place."""
        role = self.person_role
        if role is None or self.person:
            return self
        out = role.replaces
        nodes, topics = [], []
        for n in self.core_nodes:
            if n not in out:
                nodes.append(n)
            elif role.input_node and role.input_node not in nodes:
                nodes.append(role.input_node)
        for tp in self.topics:
            if tp.name in role.drops:
                continue
            # the input node publishes what the replaced nodes did and reads what they read
            pub = role.input_node if tp.publisher in out else tp.publisher
            cons = (role.input_node if c in out else c for c in tp.consumers)
            topics.append(replace(tp, publisher=pub or tp.publisher, consumers=tuple(
                dict.fromkeys(c for c in cons if c and c != pub))))
        if role.input_node:
            topics.append(PERSON_INPUT_TOPIC)
        return replace(self, core_nodes=tuple(nodes), topics=tuple(topics), person=True)

    def with_display(self) -> GraphSpec:
        """The graph with the subject display node (and its frame reports, recorded)."""
        if self.display:
            return self
        return replace(self, topics=self.topics + (DISPLAY_FRAMES_TOPIC,), display=True)


GRAPHS = {g.experiment: g for g in (
    GraphSpec('roll_tracking', CORE_NODES, TOPICS, PersonRole(
        ('arm_plant', 'nms_controller'), 'joystick',
        ('/nms/controller/state', '/nms/pilot/command'), 'pilot',
        'the pilot: the joystick is the side stick (the arm, the controller and the pilot '
        'model are not run; the roll system and the display are)')),
    GraphSpec('hardware_perturbation', HW_CORE_NODES, HW_TOPICS, PersonRole(
        ('arm_plant', 'nms_controller'), 'joystick', ('/nms/subject/state',), 'error_bar',
        'the subject at the stick: the joystick gives the moment on the stick, the EMG '
        'comes from the amplifier (LSL)')),
    GraphSpec('virtual_limb', LIMB_CORE_NODES, LIMB_TOPICS, PersonRole(
        ('nms_controller',), None, ('/nms/limb/subject',), 'limb',
        'the subject: the EMG from the amplifier (LSL) drives the virtual limb')),
)}


def graph_for(experiment: str, person: bool = False, display: bool = False) -> GraphSpec:
    """The graph an experiment runs: with a person in their role, with the display node."""
    g = GRAPHS[experiment]
    g = g.for_person() if person else g
    return g.with_display() if display else g


_VARIANTS = tuple(graph_for(e, p, d) for e in GRAPHS for p in (False, True)
                  for d in (False, True))
#: Every node any experiment runs (config sections, introspection).
ALL_NODE_NAMES = tuple(dict.fromkeys(n for g in _VARIANTS for n in g.node_names))
#: Every data topic of any experiment, first definition by name (bag tools, introspection).
_ALL: dict[str, Topic] = {}
for _g in _VARIANTS:
    for _tp in _g.topics:
        _ALL.setdefault(_tp.name, _tp)
ALL_DATA_TOPICS = tuple(_ALL.values())

CONTROL_TOPIC = Topic(
    '/nms/control', STRING, None, QosSpec('reliable', 'transient_local', 10), 'orchestrator',
    ('*',), 'per run', 'JSON commands: {"cmd": "prepare"|"go"|"stop"|"close"|"shutdown", '
    '"run": k, ...; "nodes": [...] addresses some nodes only}')
STATUS_TOPIC = Topic(
    '/nms/status', STRING, None, QosSpec('reliable', 'volatile', 200), '*',
    ('orchestrator',), '10 Hz + events', 'JSON node status: {"node", "state", "run", ...}')


ESTOP_TOPIC = Topic(
    '/nms/estop', STRING, None, QosSpec('reliable', 'volatile', 10), '*', ('stick_servo',),
    'on demand', 'emergency stop from any node or the experimenter: data = JSON {"reason", '
    '"stamp_ns" (Unix time of the request), "source"}, or plain text (the reason); also a '
    'std_srvs/srv/Trigger service of the same name on stick_servo')
EXPERIMENTER_TOPIC = Topic(
    '/nms/experimenter', STRING, None, QosSpec('reliable', 'volatile', 10), 'display',
    ('orchestrator',), 'on demand', "the experimenter's commands from their view: JSON "
    '{"cmd": "start"|"pause"|"resume"|"abort", "reason", "stamp_ns"} (e-stop goes to the '
    'stick directly, as nms estop)')
RECORDER_PROGRESS_TOPIC = Topic(
    '/nms/recorder/progress', 'std_msgs/msg/Int64', None, QosSpec('reliable', 'volatile', 10),
    'recorder', ('stick_servo',), 'every 64 ticks', 'ticks recorded on every data topic: in '
    'lock-step the stick servo runs at most LOCKSTEP_WINDOW ticks ahead of it, so that no '
    "publisher outruns the recorder's queue")
#: Lock-step: most ticks the pace-maker may run ahead of the recorder (depth 4000 messages
#: per topic; the pilot leads the stick by up to dt_p / h more).
LOCKSTEP_WINDOW = 1000


def estop_socket(domain_id: int) -> bytes:
    """Abstract Unix datagram address of the stick servo's local e-stop port on this host:
    reached with no DDS discovery (which takes 0.25 or 2.3 s for a new process), it carries
    the same JSON as ``/nms/estop`` and answers with an acknowledgement."""
    return f'\0nms/estop/{int(domain_id)}'.encode()


def topic_by_name(name: str) -> Topic:
    for tp in TOPICS + HW_TOPICS + LIMB_TOPICS + (PERSON_INPUT_TOPIC, DISPLAY_FRAMES_TOPIC,
                                                  CONTROL_TOPIC, STATUS_TOPIC, ESTOP_TOPIC,
                                                  RECORDER_PROGRESS_TOPIC, EXPERIMENTER_TOPIC):
        if tp.name == name:
            return tp
    raise KeyError(name)


# Columns of `nms bag export`: (column, topic, field); one row per servo tick.
EXPORT_COLUMNS = (
    ('t', '/nms/stick/state', 't'),
    ('x_s', '/nms/stick/state', 'x_s'),
    ('xd_s', '/nms/stick/state', 'xd_s'),
    ('m_s', '/nms/arm/state', 'm_s'),
    ('x_l', '/nms/arm/state', 'x_l'),
    ('x_t', '/nms/pilot/command', 'x_t'),
    ('x_li', '/nms/controller/state', 'x_li'),
    ('q_f', '/nms/controller/state', 'q_f'),
    ('q_n', '/nms/controller/state', 'q_n'),
    ('q_m', '/nms/controller/state', 'q_m'),
    ('phi', '/nms/display/state', 'phi'),
    ('e', '/nms/display/state', 'e'),
    ('i_1', '/nms/stick/state', 'i_1'),
    ('i_2', '/nms/display/state', 'i_2'),
)
#: `nms bag export` of a stick-perturbation run, one row per servo tick; the subject's
#: columns only where a model subject took part (a person has no /nms/subject/state).
HW_EXPORT_COLUMNS = (
    ('t', '/nms/stick/state', 't'),
    ('phase', '/nms/perturbation/state', 'phase'),
    ('x_cmd', '/nms/perturbation/state', 'x_cmd'),
    ('x_s', '/nms/stick/state', 'x_s'),
    ('xd_s', '/nms/stick/state', 'xd_s'),
    ('m_meas', '/nms/perturbation/state', 'm_meas'),
    ('status', '/nms/stick/state', 'status'),
    ('m_s', '/nms/arm/state', 'm_s'),
    ('x_l', '/nms/arm/state', 'x_l'),
    ('q_m', '/nms/subject/state', 'q_m'),
    ('q_c', '/nms/subject/state', 'q_c'),
    ('q_w', '/nms/subject/state', 'q_w'),
    ('a', '/nms/subject/state', 'a'),
) + tuple((f'sre{i}', '/nms/emg/envelope', f'sre{i}') for i in range(1, EMG_SLOTS + 1)) + (
    ('score', '/nms/emg/envelope', 'score'),
)
OPTIONAL_EXPORT_TOPICS = ('/nms/subject/state', '/nms/arm/state')


def export_columns(topics) -> tuple:
    """The export columns for a bag holding ``topics``: a stick-perturbation run's if it
    has the protocol state (without the optional topics it lacks), else roll tracking's."""
    topics = set(topics)
    if '/nms/perturbation/state' not in topics:
        return EXPORT_COLUMNS
    return tuple(c for c in HW_EXPORT_COLUMNS
                 if c[1] in topics or c[1] not in OPTIONAL_EXPORT_TOPICS)
