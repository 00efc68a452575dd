# Study A, Experiment 2 (SPEC A6): closed-loop roll tracking with two multisine
# disturbances, model subject, stick in admittance mode. SI units unless the key says.
# Every key can be overridden: nms experiment FILE --out DIR --set runs=2 --set stick=3
experiment: roll_tracking
description: SPEC A6 closed-loop roll tracking with two multisine disturbances
subject: subject3          # a name in config/subjects/ or a path to a subject YAML
stick: 1                   # 1 standard, 2 no spring, 3 high mass (SPEC A1)
runs: 8                    # runs per configuration, same disturbances (SPEC A6)
run_in_s: 15.0             # run-in before the measurement window
measure_s: 81.92           # measurement window: integer periods of every sine
rate_hz: 500.0             # servo and simulation rate (SPEC A1)
clock: lockstep            # lockstep: deterministic, as fast as it can; realtime: wall clock
seed: 1                    # run r uses seed + r for the remnant
remnant: true              # pilot remnant on (identification needs it)
disturbance_i1: true       # moment on the stick
disturbance_i2: true       # at the controlled-system input
lever_m: 0.35              # elbow-to-grip lever r [choice]
domain_id: -1              # ROS domain of this experiment; -1 picks one at random
connect_timeout_s: 30.0
stall_timeout_s: 20.0       # abort a run that makes no progress
hang_timeout_s: 0.8         # a node silent this long aborts the run (nodes report at 10 Hz)
rt_priority: 40             # realtime: SCHED_FIFO priority of the loop nodes, if allowed; 0 off
block_ticks: 8              # records per message off the stick-arm loop (1: one per tick)
cpu_layout: auto            # loop_core: stick + arm on one CPU (auto: in lock-step only)
nodes:                     # per-node ROS parameter overrides (node: ros__parameters:)
  stick_servo:
    ros__parameters:
      position_limit_deg: 22.0
      velocity_limit_deg_s: 600.0
      moment_limit_Nm: 60.0
