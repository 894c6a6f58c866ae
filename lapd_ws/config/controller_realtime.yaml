# Tube-based NMPC settings for the graph in real time (scripts/launch_*.sh --mode realtime).
# The same as controller.yaml but for the ancillary step: M = 1, the paper's, so that a
# real-time run compares with lapd-sim's paper case study.  The M = 8 gains of
# controller.yaml (designed for a delay-free loop at 0.03 mm) oscillated while the loop
# sensor -> ancillary -> supervisor -> stage had 5-20 ms of delay; since that delay is
# ~2 ms (docs/graph.md, CPU budget) they run in real time too:
# `launch_cell.sh --mode realtime --controller-config lapd_ws/config/controller.yaml` gave
# max |e_H| 0.0131-0.0134 mm and mean |e_T| 0.87-0.98 K in two runs (M = 1: 0.045 mm, 5.1 K).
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
  substeps: 1                 # M: ancillary step = Delta s / M (M = 1 is the paper)
  disturbance_height_m: 2.0e-4       # W: |w_H| <= 0.2 mm per Delta s
  disturbance_temperature_K: 100.0   # W: |w_T| <= 100 K per Delta s
  saturate: true              # saturate the applied input to U
