"""Simulated laser-cladding plant for lapd."""
