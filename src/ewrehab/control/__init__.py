"""Control: the robot plant model, the admittance outer loop, inner-loop controllers (DE-SMC,
PD, AF-PID) and their tuning. Control knows nothing of the runtime."""
