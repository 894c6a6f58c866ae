"""Unit conversions at the wire boundary (REP 103: Temperature in deg C)."""

from __future__ import annotations

#: 0 deg C in kelvin.
ZERO_CELSIUS_K = 273.15


def kelvin_to_celsius(temperature_K):
    """Kelvin to degrees Celsius.

    Parameters
    ----------
    temperature_K : float or ndarray
        Temperature [K].

    Returns
    -------
    float or ndarray
        Temperature [deg C].
    """
    return temperature_K - ZERO_CELSIUS_K


def celsius_to_kelvin(temperature_C):
    """Degrees Celsius to kelvin.

    Parameters
    ----------
    temperature_C : float or ndarray
        Temperature [deg C].

    Returns
    -------
    float or ndarray
        Temperature [K].
    """
    return temperature_C + ZERO_CELSIUS_K
