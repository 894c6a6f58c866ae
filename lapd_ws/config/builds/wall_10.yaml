# A 10-layer wall (docs/builds.md): the paper's case-study track (Sec. 4, Fig. 7) deposited ten
# times on top of itself, back and forth, with a 10 s dwell between layers while the head turns.
# The true plant keeps the case study's +10 % on eta_m and eta_q; the part heats up layer by layer
# (cell.yaml part_heat), a disturbance the controllers do not model.
# Units are in the keys (mm, K, W, mm/s, s).
name: wall_10
layers: 10
direction: alternating
dwell_s: 10.0
substrate: {temperature_K: 293.0}
track_length_mm: 50.0
reference:
  height_mm: {type: sine, offset: 0.8, amplitude: 0.2, period_mm: 25.0, phase_deg: 0.0}
  temperature_K:
    type: piecewise_linear
    points_mm: [[0.0, 2050.0], [12.0, 2050.0], [16.0, 2150.0], [30.0, 2150.0], [34.0, 2100.0], [50.0, 2100.0]]
initial: {height_mm: 0.7, temperature_K: 2000.0, power_W: 840.0, speed_mm_s: 5.0}
plant:
  eta_m_scale: 1.1
  eta_q_scale: 1.1
  noise: {height_mm: 0.0, temperature_K: 0.0, seed: 0}
metrics: {skip_mm: 5.0}
