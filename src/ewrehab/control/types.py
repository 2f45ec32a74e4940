"""Shared types of the control layer. Joint order everywhere: (elbow alpha, wrist beta,
radioulnar gamma); angles in rad, velocities in rad/s, torques in N*m."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..joints import JOINTS, JointState

__all__ = ["JOINTS", "JointState", "Reference", "DynamicsModel", "Controller"]


@dataclass
class Reference:
    """Desired trajectory at one instant: q_d (3,) rad, qd_d (3,) rad/s, qdd_d (3,) rad/s^2."""

    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray


class DynamicsModel(Protocol):
    """Rigid-body model M(q) qdd + C(q, qd) qd + G(q) = tau (the controller's nominal one, or the truth)."""

    def mass(self, q: np.ndarray) -> np.ndarray:
        """M(q), (3, 3) kg*m^2."""

    def coriolis(self, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
        """C(q, qd), (3, 3) N*m*s."""

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """G(q), (3,) N*m."""


class Controller(Protocol):
    """Inner-loop tracking controller: measured state and desired trajectory -> joint torques."""

    def reset(self) -> None:
        """Forget internal state (integrators, filters)."""

    def update(self, state: JointState, ref: Reference, dt: float) -> np.ndarray:
        """Joint torque command (3,) N*m for one control period of ``dt`` s."""
