"""Types shared by every layer: the joint order (elbow alpha, wrist beta, radioulnar gamma)
and a measured joint state. Angles in rad, velocities in rad/s."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

JOINTS = ("elbow", "wrist", "radioulnar")


@dataclass
class JointState:
    """Measured robot joint state: q (3,) rad, qd (3,) rad/s."""

    q: np.ndarray
    qd: np.ndarray
