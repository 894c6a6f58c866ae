# Simulated cell around the melt pool (lapd_plant.cell, lapd-plant-node `cell_file`).
# SI units (the unit is in each key or in the comment).  Every key is optional;
# the values below are the defaults.  See docs/plant_model.md.

# Stage position at start [m]: at rest, before the start point s = 0 (run-up room).
stage_start_m: -2.0e-3
# Stage acceleration limit [m/s^2] (speed commands are followed under it).
max_acceleration_m_per_s2: 0.5
# Delay between the laser enable command and the laser state [s] (0.0 = obeyed at once).
laser_response_s: 0.0
# Seed of the sensor noise/dropout generators; absent = the scenario's plant.noise.seed.
# seed: 0

# Sensor channels.  rate_hz: samples per second (realtime mode; lockstep samples every step);
# noise: std of zero-mean Gaussian noise (absent = the scenario's plant.noise for pyrometer/ccd);
# latency_s: delay from measurement to publication [s] (the stamp stays the measurement time);
# dropout_probability: probability that a sample is lost, in [0, 1).
pyrometer:            # melt-pool temperature; noise in K; the ancillary loop runs on its samples
  rate_hz: 200.0
  # noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0
ccd:                  # layer height at the current stage position; noise in m
  rate_hz: 100.0
  # noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0
stage:                # stage position and velocity; noise (position) in m
  rate_hz: 100.0
  noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0

# The part's lumped heat (multi-layer builds, lapd_plant.part_heat; docs/plant_model.md):
# C dT_p/dt = absorptivity q - loss (T_p - T_0); T_p is the ambient T_0 of Eq. (7) for the pool.
part_heat:
  heat_capacity_J_per_K: 51.0       # C: a 100 x 20 x 5 mm steel strip (78 g x 658 J/kg K) with its wall
  loss_coefficient_W_per_K: 0.2     # h: convection + linearised radiation from 0.0052 m^2, and the fixture
  absorptivity: 0.35                # a: fraction of the laser power the part takes in (steel near 1 um)
