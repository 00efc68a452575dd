# Study B model subject (SPEC B6): learns the actuator with practice (two-rate rule), plans
# with its internal model of the actuator it practised with, corrects undershoots with a
# second submovement, and records what it did. Values not given keep the defaults of
# nms_nodes.science.limb.subject.SubjectParams (their docstring says what each means).
name: limb_subject1
description: default model subject of the virtual-limb study
model_inertia: 0.5        # kg m^2, the limb it believes in (SPEC B1)
model_damping: 1.5        # Nm s/rad
gain_prior: 65.0          # Nm per unit excitation, believed before practice
a_fast: 0.59              # fast state retention (Smith et al. 2006)
b_fast: 0.21              # fast state learning rate
a_slow: 0.998             # slow state retention [choice]
b_slow: 0.05              # slow state learning rate [choice]
amp_cv: 0.05              # signal-dependent motor noise (amplitude)
dur_cv: 0.05              # and duration
correct: true             # corrects movements that stop short
correction_fraction: 0.7  # decides while the limb still moves at 70 % of its peak speed
correction_amp: 1.0       # a corrective burst as strong as the primary one
# Practised speeds (issue 24): with SPEC B1's f = 1.5 Nm s/rad a burst of 20 % moves the limb
# at 140 deg/s; the study's practised subjects move at ~36 (mean) and ~52 deg/s (peak). This
# subject plans excitations just above the Coulomb friction, held for up to 2.5 s: 3.2 %
# rising to 4.6 % with practice, which gives 33-39 (mean) and 43-54 deg/s (peak) in the last
# block (docs/analysis_virtual_limb.md). Its prior gain (65 Nm) lies above both actuators'
# in the naive internal model (about 42 for the muscle, 51 for the force generator at these
# bursts); in the muscle internal model they are 46-55 and 66-76.
amp_start: 0.032          # planned amplitude before practice
amp_final: 0.046          # and after (time constant amp_trials, default 60 trials)
dur_max: 2.5              # s, the longest burst it plans
