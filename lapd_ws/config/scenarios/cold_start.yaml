# The paper's track (Sec. 4) started the way a real cell starts: no `initial:`, so the
# stage is at rest before the start point, the part at ambient temperature and nothing
# deposited; at laser-on (s = 0) the controllers command the start-up input (the model's
# inverse steady state of the reference at s = 0) until the pyrometer shows a melt pool
# (T > T_m), which forms under the model (Eq. 7; Eq. 2 deposits only above T_m).
# Same desired profiles and plant mismatch as paper_case_study.yaml; see docs/scenarios.md.
name: cold_start
track_length_mm: 50.0
reference:
  height_mm: {type: sine, offset: 0.8, amplitude: 0.2, period_mm: 25.0, phase_deg: 0.0}
  temperature_K:
    type: piecewise_linear
    points_mm: [[0.0, 2050.0], [12.0, 2050.0], [16.0, 2150.0], [30.0, 2150.0], [34.0, 2100.0], [50.0, 2100.0]]
plant:
  eta_m_scale: 1.1
  eta_q_scale: 1.1
  noise: {height_mm: 0.0, temperature_K: 0.0, seed: 0}
metrics: {skip_mm: 5.0}
