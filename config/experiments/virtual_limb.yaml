# Study B (SPEC B1-B6): the EMG-driven virtual limb. One session (one bag): the EMG
# calibration (rest, then MVCs; SPEC B2), then 4 blocks x 69 trials with near/far probes
# every 10 trials and the actuator switched silently at trials 25, 45 and 65 (SPEC B4).
# The group practises with the muscle or the force generator. A model subject (SPEC B6)
# stands in for a person; with a person, its EMG comes from the amplifier's LSL stream:
#   nms experiment config/experiments/virtual_limb.yaml --set clock=realtime \
#     --set nodes.emg_acquisition.source=lsl --set nodes.emg_acquisition.lsl_name=AMP
experiment: virtual_limb
description: Study B virtual-limb learning and generalisation session
group: muscle              # muscle | force_generator: the actuator practised with
limb_subject: limb_subject1  # a name in config/limb_subjects/ or a path
trials: 0                  # scheduled trials to run; 0: all 276
rate_hz: 75.0              # frame rate of the task, the display and the ADC (SPEC B2, B4)
clock: lockstep            # lockstep: a model subject, as fast as it can; realtime: a person
seed: 1                    # the session's noise: calibration EMG, session EMG, the subject
domain_id: -1
connect_timeout_s: 30.0
stall_timeout_s: 20.0
hang_timeout_s: 2.0
rt_priority: 40
block_ticks: 1
cpu_layout: free
