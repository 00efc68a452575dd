# Model subject 1 of Study A (SPEC A2 hardware, SPEC A4 software). SI units.
# SPEC gives no software values for subject 1 [choice]: subject 3's per-stick
# values are used (similar hardware, K_c = 300).
# stick 2: SPEC A4 marks this column as closed-loop UNSTABLE (kept as a
#   stability-check case, not a default model subject).
name: subject1
hardware:
  I_a: 0.0539
  B_m: 0.273
  K_pec: 4.45
  B_c: 8.17
  K_e: 30.0
  K_c: 300.0
software:
  stick1:
    K_p: 0.52
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.27
    K_n: 3.187
    tau_nL: 0.07
    tau_nI: 0.427
    dt_n: 0.02
    K_f: 2.952
    tau_fL: 0.0
    tau_fI: 0.4
  stick2:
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
  stick3:
    K_p: 0.489
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.213
    K_n: 1.259
    tau_nL: 0.1
    tau_nI: 0.104
    dt_n: 0.02
    K_f: 1.566
    tau_fL: 0.1
    tau_fI: 0.3
remnant:
  remnant: true
  remnant_std: 0.025       # rad; ~1/4 of var(x_t) in the default run [choice]
  remnant_corner: 10.0     # rad/s (SPEC A4)
  motor_noise_std: 0.0     # optional noise on q_m
