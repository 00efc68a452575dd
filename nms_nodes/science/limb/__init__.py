"""Study B's virtual limb (SPEC B1-B6): plant, EMG to excitation, task, protocol, subject.

ROS-free; numpy/scipy only. Modules: ``params`` (constants and [choice]s), ``plant`` (limb,
force generator, Hill muscle), ``excitation`` (envelope at the ADC, calibration),
``task`` (trial logic and display state), ``protocol`` (the 276-trial schedule),
``subject`` (a model subject that learns), ``simulate`` (a whole session in-process).
"""
