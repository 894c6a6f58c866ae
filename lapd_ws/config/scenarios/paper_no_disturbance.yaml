# The paper's desired profiles (Sec. 4) on a plant equal to the nominal model: the
# disturbance-free reference of the offset-free comparison (docs/controller.md).
# Units in the keys; docs/scenarios.md.
name: paper_no_disturbance
track_length_mm: 50.0
reference:
  height_mm: {type: sine, offset: 0.8, amplitude: 0.2, period_mm: 25.0, phase_deg: 0.0}
  temperature_K:
    type: piecewise_linear
    points_mm: [[0.0, 2050.0], [12.0, 2050.0], [16.0, 2150.0], [30.0, 2150.0], [34.0, 2100.0], [50.0, 2100.0]]
initial: {height_mm: 0.7, temperature_K: 2000.0, power_W: 840.0, speed_mm_s: 5.0}
plant:
  eta_m_scale: 1.0
  eta_q_scale: 1.0
  noise: {height_mm: 0.0, temperature_K: 0.0, seed: 0}
metrics: {skip_mm: 5.0}
