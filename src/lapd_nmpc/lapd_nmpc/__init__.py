"""Nominal nonlinear MPC for the lapd laser cladding cell."""
