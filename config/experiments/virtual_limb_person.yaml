# Study B (SPEC B1-B6) with a person: their EMG (the amplifier's Lab Streaming Layer
# stream) drives the virtual limb they see (SPEC B4: limb, reference line, start and target
# circles, movement and best times, ding/buzz/applause). The model subject is not started.
# One command (with the amplifier streaming, type EMG):
#   nms experiment config/experiments/virtual_limb_person.yaml --out DIR
experiment: virtual_limb
description: Study B virtual-limb session with a person (EMG over LSL, limb display)
person: true
clock: realtime
rt_priority: 40
group: muscle              # muscle | force_generator: the actuator practised with
trials: 0                  # scheduled trials to run; 0: all 276
rate_hz: 75.0              # frame rate of the task, the display and the ADC (SPEC B2, B4)
seed: 1                    # the session's noise: calibration EMG, session EMG, the subject
domain_id: -1
connect_timeout_s: 30.0
stall_timeout_s: 20.0
hang_timeout_s: 2.0
nodes:
  emg_acquisition:
    ros__parameters:
      source: lsl            # the amplifier's LSL stream
      lsl_type: EMG          # the first stream of this type (or lsl_name: its name)
      lsl_name: ''
  display:                 # the subject display (port) and the experimenter's view
    ros__parameters:
      host: 127.0.0.1        # 0.0.0.0: a display browser on another machine
      port: 8760
      experimenter_port: 8761
      wait_for_start: true   # the session waits for the experimenter's start
