"""Supervisor of the lapd laser cladding cell: state machine, interlocks, actuator commands."""
