"""Simulated people: the seeded virtual subject that is the embedded default."""
