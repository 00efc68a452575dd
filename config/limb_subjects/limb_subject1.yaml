# Study B model subject (SPEC B6): learns the actuator with practice (two-rate rule), plans
# with its internal model of the actuator it practised with, corrects undershoots with a
# second submovement, and records what it did. Values not given keep the defaults of
# nms_nodes.science.limb.subject.SubjectParams (their docstring says what each means).
name: limb_subject1
description: default model subject of the virtual-limb study
model_inertia: 0.5        # kg m^2, the limb it believes in (SPEC B1)
model_damping: 1.5        # Nm s/rad
gain_prior: 70.0          # Nm per unit excitation, believed before practice
a_fast: 0.59              # fast state retention (Smith et al. 2006)
b_fast: 0.21              # fast state learning rate
a_slow: 0.998             # slow state retention [choice]
b_slow: 0.05              # slow state learning rate [choice]
amp_cv: 0.05              # signal-dependent motor noise (amplitude)
dur_cv: 0.05              # and duration
correct: true             # corrects movements that stop short
