"""Shared control-oriented MIMO model of laser cladding (paper Sec. 2), its parameters,
reference profiles and scenarios; imported by the plant, the NMPC and the ancillary loop."""
