# Control-oriented MIMO model of the laser cladding process (paper Sec. 2.2).
# SI units throughout; the unit is part of every key.  Floats are written as
# floats.  `lapd-model check FILE` validates a file like this one.  Every key is
# described once, by its setting: `lapd-model settings lapd_ws/config/model_params.yaml`
# prints them (the sections below only group them).
# settings: lapd_model.parameters.ModelParameters

# Table 1: identified parameters (Theta of Sec. 2.3); Eqs. (2), (5) and (7).
identified:
  tau_H_s: 0.1145
  tau_T_s: 0.2898
  eta_m0: 0.4224
  k_T_per_K: 0.0072
  eta_q0: 0.0545
  k_q_per_W: 1.357e-4
  k_v_s_per_m: 332.8
  D_s_per_m_W: -0.0769
  E_s_per_m: -0.9071

# Table 3: process parameters.
process:
  melting_temperature_K: 1809.0
  ambient_temperature_K: 293.0
  track_width_m: 2.0e-3
  density_kg_per_m3: 7800.0
  liquid_heat_capacity_J_per_kg_K: 804.0
  solid_heat_capacity_J_per_kg_K: 658.0
  solid_liquid_convection_W_per_m2_K: 1400.0
  gas_convection_W_per_m2_K: 24.0
  latent_heat_J_per_kg: 2.7e+5
  # 8 g/min.
  powder_feed_rate_kg_per_s: 1.3333333333333333e-4
  height_scale_m: 1.0e-3

# Table 3: actuator box U.
input_bounds:
  power_min_W: 400.0
  power_max_W: 1400.0
  speed_min_m_per_s: 0.002
  speed_max_m_per_s: 0.010

# Validity guards (NOTES.md): the aspect ratio 1 + (D q + E) v turns negative
# near the top corner of U; it is floored here so that L, A_s and A_g stay
# real and positive.
validity:
  min_aspect_ratio: 0.05
