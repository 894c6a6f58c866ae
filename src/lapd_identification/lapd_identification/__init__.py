"""Parameter identification (paper Sec. 2.3) for the lapd laser cladding cell."""
