"""Ancillary LQR feedback and tube computations for lapd tube-based NMPC."""
