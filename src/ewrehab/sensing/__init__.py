"""Sensing: handle force to joint torques (Eqs 1-13) and the sEMG chain (Eqs 14-16)."""
