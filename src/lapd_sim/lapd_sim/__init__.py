"""Offline closed-loop simulation, scenarios, metrics and figures for lapd."""
