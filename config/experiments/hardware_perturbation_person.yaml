# Study A, Experiment 1 (SPEC A5) with a person: they push the prescribed offset force on a
# joystick (an isometric force stick: its deflection is the moment on the simulated stick)
# while watching the error bar of their EMG (SPEC A5: keep the muscle activation constant);
# the EMG comes from the amplifier's Lab Streaming Layer stream. The arm and the model
# subject are not started. One command (with the amplifier streaming, type EMG):
#   nms experiment config/experiments/hardware_perturbation_person.yaml --out DIR
experiment: hardware_perturbation
description: SPEC A5 stick perturbations with a person (joystick, EMG over LSL, error bar)
person: true
clock: realtime
rt_priority: 40
subject: subject3          # a name in config/subjects/ or a path to a subject YAML
stick: 1                   # the simulated stick in run-in and run-out (SPEC A1)
offsets_n: [-12.0, -9.75, -7.5, -5.25, -3.0, -0.75, 1.5, 3.75, 6.0, 8.25, 10.5, 12.75, 15.0]
signals: [1, -1]           # 1 the test signal, -1 its mirror image
repetitions: 5
calibration_moments_nm: [-8.0, -6.0, -4.0, -2.0, 0.0, 2.0, 4.0, 6.0, 8.0]
calibration_hold_s: 4.0    # each isometric hold (the stick held at neutral)
run_in_s: 5.0              # before the test signal (SPEC A5)
run_out_s: 2.0             # after it
rate_hz: 500.0             # servo, simulation and recording rate (SPEC A5)
seed: 1                    # the protocol's order and run r's noise (seed + r - 1)
lever_m: 0.35              # elbow-to-grip lever r [choice]
domain_id: -1
connect_timeout_s: 30.0
stall_timeout_s: 20.0
hang_timeout_s: 2.0        # supervision: a node silent this long ends the run (the stick guards itself)
nodes:
  emg_acquisition:
    ros__parameters:
      source: lsl            # the amplifier's LSL stream (lsl_name, or the first of lsl_type)
      raw_rate_hz: 1000.0    # raw EMG rate: 1000, 1500 or 2000 Hz at 500 Hz
  joystick:                # the person's device: nms joystick list shows what SDL sees
    ros__parameters:
      device: ''             # '' the first joystick; an index, part of its name, or its GUID
      axis: 0                # the axis that is the stick (left-right)
      input_mode: moment     # moment: an isometric force stick; position: a stick position
      gain: 8.0              # Nm (moment) or rad (position) at full deflection (15 N x 0.35 m = 5.25 Nm)
      dead_band: 0.05        # fraction of full deflection read as 0
      invert: false
  display:                 # the subject display (port) and the experimenter's view
    ros__parameters:
      host: 127.0.0.1        # 0.0.0.0: a display browser on another machine
      port: 8760
      experimenter_port: 8761
      wait_for_start: true   # the session waits for the experimenter's start
