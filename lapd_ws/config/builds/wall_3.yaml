# A short 3-layer wall (docs/builds.md) for a quick graph run: the case study's references over a
# 20 mm track, back and forth, with a 2 s dwell; the plant keeps the case study's +10 % on eta_m and
# eta_q and the part heats up layer by layer (cell.yaml part_heat).  Units are in the keys.
name: wall_3
layers: 3
direction: alternating
dwell_s: 2.0
substrate: {temperature_K: 293.0}
track_length_mm: 20.0
reference:
  height_mm: {type: sine, offset: 0.8, amplitude: 0.2, period_mm: 20.0, phase_deg: 0.0}
  temperature_K:
    type: piecewise_linear
    points_mm: [[0.0, 2050.0], [8.0, 2050.0], [11.0, 2150.0], [20.0, 2150.0]]
initial: {height_mm: 0.7, temperature_K: 2000.0, power_W: 840.0, speed_mm_s: 5.0}
plant:
  eta_m_scale: 1.1
  eta_q_scale: 1.1
  noise: {height_mm: 0.0, temperature_K: 0.0, seed: 0}
metrics: {skip_mm: 5.0}
