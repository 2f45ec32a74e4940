"""The simulated robot: its rigid-body model (``dynamics``) and the MuJoCo plant (``mujoco_arm``)."""
