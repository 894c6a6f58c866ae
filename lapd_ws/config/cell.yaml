# Simulated cell around the melt pool (lapd_plant.cell, lapd-plant-node `cell_file`).
# SI units.  Every key is optional; the values below are the defaults.  Every key is
# described once, by its setting: `lapd-model settings lapd_ws/config/cell.yaml` prints
# them.  See docs/plant_model.md.
# settings: lapd_plant.cell.CellConfig

# Run-up room before the start point s = 0.
stage_start_m: -2.0e-3
max_acceleration_m_per_s2: 0.5
laser_response_s: 0.0
# seed: 0

# Sensor channels (rate_hz: real-time mode; lockstep samples every step).  A noise left out is
# the scenario's plant.noise.  The ancillary loop runs on the pyrometer's samples, so it is the
# fast one; the CCD and the stage encoder report at a camera's frame rate.
pyrometer:
  rate_hz: 200.0
  # noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0
ccd:
  rate_hz: 100.0
  # noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0
stage:
  rate_hz: 100.0
  noise: 0.0
  latency_s: 0.0
  dropout_probability: 0.0

# The part's lumped heat (multi-layer builds, lapd_plant.part_heat; docs/plant_model.md):
# C dT_p/dt = absorptivity q - loss (T_p - T_0); T_p is the ambient T_0 of Eq. (7) for the pool.
part_heat:
  # C: a 100 x 20 x 5 mm steel strip (78 g x 658 J/kg K) with its wall.
  heat_capacity_J_per_K: 51.0
  # h: convection + linearised radiation from 0.0052 m^2, and the fixture.
  loss_coefficient_W_per_K: 0.2
  # a: steel near 1 um.
  absorptivity: 0.35
