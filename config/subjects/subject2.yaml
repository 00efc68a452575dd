# Model subject 2 of Study A (SPEC A2 hardware, SPEC A4 software). SI units.
# stick 3: SPEC A4 marks this column as closed-loop UNSTABLE (kept as a
#   stability-check case, not a default model subject).
name: subject2
hardware:
  I_a: 0.0656
  B_m: 0.32
  K_pec: 7.57
  B_c: 10.54
  K_e: 30.0
  K_c: 3000.0
software:
  stick1:
    K_p: 0.256
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.247
    K_n: 1.2
    tau_nL: 0.2
    tau_nI: 0.491
    dt_n: 0.02
    K_f: 1.546
    tau_fL: 0.1
    tau_fI: 0.3
  stick2:
    K_p: 0.707
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.309
    K_n: 1.287
    tau_nL: 0.1
    tau_nI: 0.273
    dt_n: 0.02
    K_f: 3.309
    tau_fL: 0.1
    tau_fI: 0.5
  stick3:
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
remnant:
  remnant: true
  remnant_std: 0.025       # rad; ~1/4 of var(x_t) in the default run [choice]
  remnant_corner: 10.0     # rad/s (SPEC A4)
  motor_noise_std: 0.0     # optional noise on q_m
