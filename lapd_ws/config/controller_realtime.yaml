# Tube-based NMPC settings for the graph in real time (scripts/launch_*.sh --mode realtime):
# controller.yaml with the paper's ancillary step M = 1, so that a real-time run compares with
# lapd-sim's paper case study (docs/graph.md, "realtime", gives the figures of both files in
# real time).  Every key is described once, by its setting:
# `lapd-model settings lapd_ws/config/controller_realtime.yaml` prints them.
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
  # M = 1: the paper's.
  substeps: 1
  disturbance_height_m: 2.0e-4
  disturbance_temperature_K: 100.0
  saturate: true
  # At most the cell supervisor's DEPOSIT rate limits (its defaults): an answer it clips is not
  # the input the estimator and the NMPC take as applied (docs/controller.md, "The loop").
  max_power_rate_W_per_s: 20000.0
  max_speed_rate_m_per_s2: 0.5
