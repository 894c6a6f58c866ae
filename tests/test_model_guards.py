"""Validity guards of the model (NOTES.md): real, finite outputs on all of U.

The aspect ratio 1 + (D q + E) v turns negative near the top corner of the
actuator box; the model floors it at params.min_aspect_ratio.  H enters A_g
as max(H, 0).  With these guards every model output must be real and finite
for q in [400, 1400] W, v in [2, 10] mm/s, H in [0, 3 mm], T in (0, 4000] K.
"""
import numpy as np
import pytest
from numpy.testing import assert_allclose

from lapd_model import model
from lapd_model.parameters import load_model_parameters


@pytest.fixture(scope="module")
def params():
    return load_model_parameters()


@pytest.fixture(scope="module")
def grid():
    """Dense (q, v, H, T) grid, broadcast as a 4-D array (41 x 41 x 16 x 25 = 672,400 points)."""
    q = np.linspace(400.0, 1400.0, 41).reshape(-1, 1, 1, 1)
    v = np.linspace(0.002, 0.010, 41).reshape(1, -1, 1, 1)
    h = np.linspace(0.0, 3e-3, 16).reshape(1, 1, -1, 1)
    t = np.concatenate([[1e-3, 1.0, 293.0, 1809.0], np.linspace(0.0, 4000.0, 22)[1:]]).reshape(1, 1, 1, -1)
    return np.broadcast_arrays(q, v, h, t)


def _outputs(q, v, h, t, params):
    ref = model.ReferencePoint(height_m=8e-4, dheight_ds=0.0, temperature_K=2100.0, dtemperature_ds=0.0)
    length = model.melt_pool_length(q, v, params)
    e_h, e_t = model.errors_from_state(h, t, ref, params)
    u1, u2 = model.normalised_from_inputs(q, v, params)
    return {
        "eta_m": model.powder_catch_efficiency(t, params),
        "eta_q": model.laser_absorptivity(q, v, params),
        "aspect_ratio": model.aspect_ratio(q, v, params),
        "L": length,
        "A_s": model.liquid_solid_area(length, params),
        "A_g": model.liquid_gas_area(length, h, params),
        "H_ss": model.steady_state_height(t, v, params),
        "T_ss": model.steady_state_temperature(q, v, h, params),
        "dH/dt, dT/dt": np.stack(model.time_derivatives(h, t, q, v, params)),
        "dH/ds, dT/ds": np.stack(model.spatial_derivatives(h, t, q, v, params)),
        "F1, F2": np.stack(model.tracking_error_dynamics(e_h, e_t, u1, u2, ref, params)),
    }


def test_every_output_real_and_finite_on_U(params, grid):
    with np.errstate(invalid="raise", divide="raise", over="raise"):
        outputs = _outputs(*grid, params)
    for name, value in outputs.items():
        value = np.asarray(value)
        assert np.isrealobj(value), name
        assert np.all(np.isfinite(value)), f"{name}: {np.count_nonzero(~np.isfinite(value))} non-finite values"


def test_geometry_strictly_positive_on_U(params, grid):
    q, v, h, _ = grid
    ratio = model.aspect_ratio(q, v, params)
    assert ratio.min() >= params.min_aspect_ratio
    length = model.melt_pool_length(q, v, params)
    assert model.liquid_solid_area(length, params).min() > 0.0
    assert model.liquid_gas_area(length, h, params).min() > 0.0


def test_aspect_ratio_guard_at_top_corner(params):
    q, v = 1344.0, 0.0096
    # Raw: 1 + (-0.0769 * 1344 - 0.9071) * 0.0096 = 1 - 104.2607 * 0.0096 = 1 - 1.00090272 = -0.00090272
    raw_by_hand = -0.00090272
    unguarded = params.replace(min_aspect_ratio=-np.inf)  # fmax(raw, -inf) = raw
    assert_allclose(model.aspect_ratio(q, v, unguarded), raw_by_hand, rtol=1e-6)
    assert_allclose(model.aspect_ratio(q, v, unguarded), -0.0009, atol=5e-5)
    assert model.aspect_ratio(q, v, params) == params.min_aspect_ratio
    # Without the guard A_g would be NaN there (negative base to the power 1.6).
    with np.errstate(invalid="ignore"):
        assert np.isnan(model.liquid_gas_area(model.melt_pool_length(q, v, unguarded), 1e-3, unguarded))
    assert np.isfinite(model.liquid_gas_area(model.melt_pool_length(q, v, params), 1e-3, params))


@pytest.mark.parametrize("negative_height", [-1e-9, -1e-4, -3e-3])
def test_negative_height_is_zero_in_A_g(params, negative_height):
    length = model.melt_pool_length(1000.0, 0.005, params)
    assert_allclose(model.liquid_gas_area(length, negative_height, params),
                    model.liquid_gas_area(length, 0.0, params), rtol=0, atol=0)
    assert_allclose(model.steady_state_temperature(1000.0, 0.005, negative_height, params),
                    model.steady_state_temperature(1000.0, 0.005, 0.0, params), rtol=0, atol=0)
