# Mixed-sign mismatch (offset-free controller, docs/controller.md): the powder catchment is
# 10 % low (a partly clogged nozzle) while the absorptivity is 10 % high (a darker, hotter
# part), on a profile of its own: a shorter, lower height wave and a temperature that steps
# down then up.  The two errors pull the height in opposite directions through the coupling
# (a hotter pool catches more powder), so a tube sized for one sign does not help the other.
# Feasible inside V for the nominal model and for this plant.  Units in the keys; docs/scenarios.md.
name: mixed_sign
track_length_mm: 50.0
reference:
  height_mm: {type: sine, offset: 0.75, amplitude: 0.15, period_mm: 20.0, phase_deg: 90.0}
  temperature_K:
    type: piecewise_linear
    points_mm: [[0.0, 2100.0], [15.0, 2100.0], [19.0, 2030.0], [32.0, 2030.0], [36.0, 2130.0], [50.0, 2130.0]]
initial: {height_mm: 0.7, temperature_K: 2000.0, power_W: 840.0, speed_mm_s: 5.0}
plant:
  eta_m_scale: 0.9
  eta_q_scale: 1.1
  noise: {height_mm: 0.0, temperature_K: 0.0, seed: 0}
metrics: {skip_mm: 5.0}
