"""Hardware backends: the devices the runtime reads and drives (sEMG, handle force, drives)."""
