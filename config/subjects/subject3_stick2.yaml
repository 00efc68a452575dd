# Subject 3, stick 2: flat form (exactly the SPEC keys + remnant). SI units.
# SPEC A4: closed-loop UNSTABLE as read; a stability-check case.
I_a: 0.0417
B_m: 0.538
K_pec: 9.14
B_c: 7.01
K_e: 30.0
K_c: 300.0
K_p: 0.274
tau_pL: 0.0
tau_pI: 0.0
dt_p: 0.259
K_n: 1.345
tau_nL: 0.1
tau_nI: 0.477
dt_n: 0.02
K_f: 3.199
tau_fL: 0.0
tau_fI: 0.3
remnant: true
remnant_std: 0.025
remnant_corner: 10.0
motor_noise_std: 0.0
