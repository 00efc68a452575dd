# Model subject 4 of Study A (SPEC A2 hardware, SPEC A4 software). SI units.
name: subject4
hardware:
  I_a: 0.0906
  B_m: 0.292
  K_pec: 8.67
  B_c: 13.56
  K_e: 30.0
  K_c: 300.0
software:
  stick1:
    K_p: 0.946
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.212
    K_n: 1.425
    tau_nL: 0.1
    tau_nI: 0.138
    dt_n: 0.02
    K_f: 2.969
    tau_fL: 0.1
    tau_fI: 0.5
  stick2:
    K_p: 0.769
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.267
    K_n: 5.443
    tau_nL: 0.1
    tau_nI: 0.312
    dt_n: 0.02
    K_f: 7.846
    tau_fL: 0.1
    tau_fI: 0.5
  stick3:
    K_p: 0.689
    tau_pL: 0.0
    tau_pI: 0.0
    dt_p: 0.247
    K_n: 1.704
    tau_nL: 0.08
    tau_nI: 0.056
    dt_n: 0.02
    K_f: 6.612
    tau_fL: 0.08
    tau_fI: 0.5
remnant:
  remnant: true
  remnant_std: 0.025       # rad; ~1/4 of var(x_t) in the default run [choice]
  remnant_corner: 10.0     # rad/s (SPEC A4)
  motor_noise_std: 0.0     # optional noise on q_m
