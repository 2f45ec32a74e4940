"""Experiments that regenerate the paper's tables from simulation or analyse recordings."""
