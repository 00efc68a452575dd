# Subject 2, stick 3: flat form (exactly the SPEC keys + remnant). SI units.
# SPEC A4: closed-loop UNSTABLE as read; a stability-check case.
I_a: 0.0656
B_m: 0.32
K_pec: 7.57
B_c: 10.54
K_e: 30.0
K_c: 3000.0
K_p: 0.437
tau_pL: 0.0
tau_pI: 0.0
dt_p: 0.285
K_n: 1.591
tau_nL: 0.1
tau_nI: 0.119
dt_n: 0.02
K_f: 6.521
tau_fL: 0.0
tau_fI: 0.3
remnant: true
remnant_std: 0.025
remnant_corner: 10.0
motor_noise_std: 0.0
