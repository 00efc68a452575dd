# Study A, Experiment 1 (SPEC A5): stick perturbations to identify the arm's hardware.
# The session: isometric EMG calibration holds, then 13 offset forces x 2 signals x 5
# repetitions = 130 tests in a seeded random order; one bag per hold or test. In each test
# the stick is the simulated stick (run-in, run-out, the servo adding the negative offset
# moment) and in position mode on the test signal in between; the subject holds the offset.
# Every key can be overridden: nms experiment FILE --out DIR --set repetitions=1
experiment: hardware_perturbation
description: SPEC A5 stick-perturbation tests for the hardware identification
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
clock: lockstep            # lockstep: a model subject, as fast as it can; realtime: a person
seed: 1                    # the protocol's order and run r's noise (seed + r - 1)
lever_m: 0.35              # elbow-to-grip lever r [choice]
domain_id: -1
connect_timeout_s: 30.0
stall_timeout_s: 20.0
hang_timeout_s: 0.8
rt_priority: 40
block_ticks: 8
cpu_layout: auto
nodes:
  emg_acquisition:
    ros__parameters:
      source: model          # model | lsl (an amplifier) | bag (replay)
      raw_rate_hz: 1000.0    # raw EMG rate: 1000, 1500 or 2000 Hz at 500 Hz
