# Study A, Experiment 2 (SPEC A6) with a person: they see the pilot display (artificial
# horizon, SPEC A4) and control the roll system with a joystick standing in for the side
# stick; the stick itself is still the simulated stick in admittance mode. The arm, the
# neuromuscular controller and the pilot model are not started: the person takes their role.
# One command: nms experiment config/experiments/roll_tracking_person.yaml --out DIR
# then open the URLs it prints (the subject display; the experimenter's view, press start).
experiment: roll_tracking
description: SPEC A6 roll tracking with a person (joystick, pilot display)
person: true
clock: realtime
rt_priority: 40
subject: subject3          # a name in config/subjects/ or a path to a subject YAML
stick: 1                   # 1 standard, 2 no spring, 3 high mass (SPEC A1)
runs: 8                    # runs per configuration, same disturbances (SPEC A6)
run_in_s: 15.0             # run-in before the measurement window
measure_s: 81.92           # measurement window: integer periods of every sine
rate_hz: 500.0             # servo and simulation rate (SPEC A1)
seed: 1                    # run r uses seed + r for the remnant
remnant: true              # pilot remnant on (identification needs it)
disturbance_i1: true       # moment on the stick
disturbance_i2: true       # at the controlled-system input
lever_m: 0.35              # elbow-to-grip lever r [choice]
domain_id: -1              # ROS domain of this experiment; -1 picks one at random
connect_timeout_s: 30.0
stall_timeout_s: 20.0       # abort a run that makes no progress
hang_timeout_s: 2.0         # supervision: a node silent this long ends the run (the stick guards itself)
nodes:
  stick_servo:
    ros__parameters:
      position_limit_deg: 22.0
      velocity_limit_deg_s: 600.0
      moment_limit_Nm: 60.0
  joystick:                # the person's device: nms joystick list shows what SDL sees
    ros__parameters:
      device: ''             # '' the first joystick; an index, part of its name, or its GUID
      axis: 0                # the axis that is the stick (left-right)
      input_mode: moment     # moment: an isometric force stick; position: a stick position
      gain: 5.0              # Nm (moment) or rad (position) at full deflection
      dead_band: 0.05        # fraction of full deflection read as 0
      invert: false
  display:                 # the subject display (port) and the experimenter's view
    ros__parameters:
      host: 127.0.0.1        # 0.0.0.0: a display browser on another machine
      port: 8760
      experimenter_port: 8761
      wait_for_start: true   # the session waits for the experimenter's start
