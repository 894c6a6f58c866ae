# Tube-based NMPC settings (paper Sec. 3 and Sec. 4).  SI units; floats as floats.
# Missing keys take the paper's case-study values.

# Nominal NMPC, Eqs. (16)-(21).
nmpc:
  step_m: 2.5e-4              # Delta s, spatial sampling length (0.25 mm)
  prediction_steps: 8         # N_p
  reference_steps: 4          # N: re-plan every N Delta s
  q11: 1440.0                 # Q = diag(q11, q22) on the normalised errors
  q22: 510.0
  r11: 0.0013                 # R = diag(r11, r22) on the normalised inputs
  r22: 0.0013
  K1: 0.05                    # terminal controller (A.3)
  K2: 0.6
  input_tightening: 0.9       # alpha_2: V is U shrunk by 0.9 about its centre
  rate_limit_power: 0.21      # Delta V on q / q_bar per step
  rate_limit_speed: 0.20      # Delta V on v / v_bar per step
  terminal_constraint: false  # Eq. (21); see docs/controller.md
  integrator_substeps: 2      # RK4 steps per Delta s
  solver: sqp-condensed       # compiled Gauss-Newton SQP + DAQP (fastest converged); rti (one step per
                              # plan: preparation before the measurement, feedback after); sqp, sqp-qpoases, ipopt
  hessian: gauss-newton       # sqp, sqp-qpoases: the cost's Hessian (17)-(18), constant; or exact
  rescue_solver: ipopt        # re-solves a failed solve from the same guess; or sqp-qpoases, none
  max_iterations: 50
  tolerance: 1.0e-6           # primal and dual; tighter costs p99 time, not accuracy
  compile: true               # compile to C (cached, ~10 s once); without a C compiler: interpreted, logged

# Ancillary LQR loop and its tube, Eqs. (22)-(30).
ancillary:
  Q_K: [100.0, 10.0]          # ancillary 1 of the paper
  R_K: [1.0, 0.1]
  substeps: 8                 # M: ancillary step = Delta s / M (M = 1 is the paper; 8 is the fast default)
  disturbance_height_m: 2.0e-4       # W: |w_H| <= 0.2 mm per Delta s
  disturbance_temperature_K: 100.0   # W: |w_T| <= 100 K per Delta s
  saturate: true              # saturate the applied input to U

# Drift estimator of the offset-free controller (--controller offset-free): an EKF on
# (H, T, eta_m scale, eta_q scale); docs/controller.md, "Offset-free".
estimator:
  measurement_noise_height_m: 5.0e-6      # R: CCD height std dev per sample
  measurement_noise_temperature_K: 2.0    # R: pyrometer std dev per sample
  process_noise_height_m: 2.0e-5          # Q: model error of H per sqrt(m) of track
  process_noise_temperature_K: 20.0       # Q: model error of T per sqrt(m) of track
  scale_random_walk: 0.3                  # Q: random walk of each scale per sqrt(m) of track
  initial_scale_std: 0.2                  # P_0 of each scale at the start of a track
  scale_min: 0.5                          # admissible box of the scales
  scale_max: 1.5
  tube_sigmas: 3.0                        # the tube holds this many std devs of the scale error
