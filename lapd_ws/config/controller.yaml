# Tube-based NMPC settings (paper Sec. 3 and Sec. 4).  SI units; floats as floats.
# Missing keys take the paper's case-study values.  Every key is described once, by its
# setting: `lapd-model settings lapd_ws/config/controller.yaml` prints unit, allowed values,
# default and meaning of each (docs/controller.md).
# settings: lapd_ancillary.tube_loop.ControllerConfig

# Nominal NMPC, Eqs. (16)-(21).
nmpc:
  step_m: 2.5e-4
  prediction_steps: 8
  reference_steps: 4
  q11: 1440.0
  q22: 510.0
  r11: 0.0013
  r22: 0.0013
  K1: 0.05
  K2: 0.6
  input_tightening: 0.9
  rate_limit_power: 0.21
  rate_limit_speed: 0.20
  # Eq. (21) is left out: docs/controller.md says why.
  terminal_constraint: false
  integrator_substeps: 2
  # The fastest solver that converges (docs/controller.md, "Solvers").
  solver: sqp-condensed
  hessian: gauss-newton
  rescue_solver: ipopt
  max_iterations: 50
  # A tighter tolerance costs p99 solve time, not accuracy.
  tolerance: 1.0e-6
  compile: true

# Ancillary LQR loop and its tube, Eqs. (22)-(30).
ancillary:
  # Ancillary 1 of the paper.
  Q_K: [100.0, 10.0]
  R_K: [1.0, 0.1]
  # The fast default; M = 1 is the paper's (controller_realtime.yaml).
  substeps: 8
  disturbance_height_m: 2.0e-4
  disturbance_temperature_K: 100.0
  saturate: true
  # At most the cell supervisor's DEPOSIT rate limits (its defaults): an answer it clips is not
  # the input the estimator and the NMPC take as applied (docs/controller.md, "The loop").
  max_power_rate_W_per_s: 20000.0
  max_speed_rate_m_per_s2: 0.5

# Drift estimator of the offset-free controller (--controller offset-free): an EKF on
# (H, T, eta_m scale, eta_q scale, T_0 offset); docs/controller.md, "Offset-free".
estimator:
  measurement_noise_height_m: 5.0e-6
  measurement_noise_temperature_K: 2.0
  process_noise_height_m: 2.0e-5
  process_noise_temperature_K: 20.0
  scale_random_walk: 0.3
  initial_scale_std: 0.2
  scale_min: 0.5
  scale_max: 1.5
  tube_sigmas: 3.0
  ambient_random_walk_K: 500.0
  initial_ambient_std_K: 30.0
  ambient_offset_min_K: -100.0
  ambient_offset_max_K: 1000.0
