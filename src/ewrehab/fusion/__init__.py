"""Fusion: Kalman fusion of measured and sEMG-estimated force (Eqs 17-18) and intention detection."""
