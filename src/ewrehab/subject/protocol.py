"""Task protocol of the virtual subject: the schedule of intended force pulses (paper section 4.1).

The default is the paper's pulse-force mode: cycles of about 1 s, each one force pulse
(smooth rise, hold, release, relaxed gap), a rest after every 10 cycles, the elbow moving
from -80 deg to -45 deg during each pulse. ``mode="radioulnar_alternating"`` alternates
supination and pronation pulses instead, so the radioulnar chain can be exercised.
``mode="passive"`` is the relaxed patient a robot moves (closed loop): no voluntary drive, only
reflexes and tremor. ``mode="active_training"`` (compliance-control experiment, paper section 4.2) alternates
pulses of intended torque in both directions of one ``joint`` (elbow flexion/extension, wrist
abduction/adduction, supination/pronation); the robot plant moves the joint (closed loop).

The schedule is drawn block by block (one block = ``cycles_per_block`` cycles followed by a
rest) from its own random stream with a fixed number of draws per cycle, so a schedule
extended block by block while streaming equals one drawn in one go.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from pydantic import Field, model_validator

from ..validated import ValidatedModel


# Columns of the schedule table (one row per cycle), times in s from the start of the run.
ONSET, RISE_END, HOLD_END, RELEASE_END, PERIOD_END, DRIVE_PEAK, MUSCLE, DIRECTION = range(8)
N_SCHEDULE_COLS = 8
DRAWS_PER_CYCLE = 5  # rise, hold, release, gap, amplitude
JOINTS = ("elbow", "wrist", "radioulnar")
# The subject's muscles: the three with an sEMG channel, then three torque-only groups. Each
# pulls one joint (index into JOINTS) in one direction (+1 flexion / abduction (radial
# deviation) / supination, -1 extension / adduction (ulnar deviation) / pronation).
MUSCLES = ("biceps", "pronator_teres", "supinator", "triceps", "wrist_abductors", "wrist_adductors")
MUSCLE_JOINT = (0, 2, 2, 0, 1, 1)
MUSCLE_SIGN = (1.0, -1.0, 1.0, -1.0, 1.0, -1.0)


def muscle_for(joint: str, direction: float) -> int:
    """The muscle (index into MUSCLES) that pulls ``joint`` in ``direction`` (+1 or -1)."""
    jj = JOINTS.index(joint)
    return next(m for m in range(len(MUSCLES)) if MUSCLE_JOINT[m] == jj and MUSCLE_SIGN[m] == direction)


class ProtocolConfig(ValidatedModel):
    """What the subject is asked to do. Angles in degrees (edge units), times in s, force in N.

    ``joint`` and ``training_torque_nm`` (elbow, wrist, radioulnar; N m) are used by
    ``mode="active_training"`` only: one cycle is one pulse, +1 and -1 in turn.
    """

    mode: Literal["elbow_pulse", "radioulnar_alternating", "active_training", "passive"] = "elbow_pulse"
    joint: Literal["elbow", "wrist", "radioulnar"] = "elbow"
    training_torque_nm: tuple[float, float, float] = (3.0, 0.5, 0.3)
    cycle_period_s: float = Field(1.0, gt=0.2, le=10.0)
    rise_fraction: float = Field(0.2, gt=0.0, lt=1.0)
    hold_fraction: float = Field(0.3, ge=0.0, lt=1.0)
    release_fraction: float = Field(0.2, gt=0.0, lt=1.0)
    timing_jitter: float = Field(0.08, ge=0.0, le=0.5)
    amplitude_jitter: float = Field(0.10, ge=0.0, le=0.5)
    peak_force_n: float = Field(20.0, gt=0.0, le=200.0)
    peak_torque_nm: float = Field(0.3, gt=0.0, le=10.0)
    cycles_per_block: int = Field(10, ge=1)
    rest_s: float = Field(5.0, ge=0.0)
    lead_in_s: float = Field(2.0, ge=0.0)
    alpha_start_deg: float = Field(-80.0, ge=-180.0, le=180.0)
    alpha_end_deg: float = Field(-45.0, ge=-180.0, le=180.0)
    beta_deg: float = Field(0.0, ge=-90.0, le=90.0)
    gamma_deg: float = Field(0.0, ge=-90.0, le=90.0)
    gamma_amplitude_deg: float = Field(30.0, ge=0.0, le=90.0)

    @model_validator(mode="after")
    def _phases_fit_in_a_cycle(self) -> "ProtocolConfig":
        if self.rise_fraction + self.hold_fraction + self.release_fraction > 1.0:
            raise ValueError("rise_fraction + hold_fraction + release_fraction must not exceed 1")
        if not all(0.0 < x <= 100.0 for x in self.training_torque_nm):
            raise ValueError("training_torque_nm must lie in (0, 100] N m")
        return self

    @property
    def gap_fraction(self) -> float:
        """Relaxed part of a cycle after the release, as a fraction of the period."""
        return max(0.0, 1.0 - self.rise_fraction - self.hold_fraction - self.release_fraction)


class PulseSchedule:
    """Growing table of intended pulses; rows as the module's column constants.

    ``peak_torque_nm`` is the subject's nominal peak torque of the primary muscle (N m),
    ``max_torque_nm`` and ``force_exponent`` the muscles' force curves (indexed by muscle
    number); the row's drive peak is the neural drive whose steady force equals the jittered
    target.
    """

    def __init__(
        self,
        protocol: ProtocolConfig,
        rng: np.random.Generator,
        period_scale: float,
        peak_torque_nm: float,
        max_torque_nm: np.ndarray,
        force_exponent: np.ndarray,
    ) -> None:
        self.protocol = protocol
        self.rng = rng
        self.period_s = protocol.cycle_period_s * period_scale
        self.peak_torque_nm = peak_torque_nm
        self.max_torque_nm = np.asarray(max_torque_nm, dtype=np.float64)
        self.force_exponent = np.asarray(force_exponent, dtype=np.float64)
        self.table = np.empty((0, N_SCHEDULE_COLS))
        self._next_block_start_s = protocol.lead_in_s

    def _add_block(self) -> None:
        p = self.protocol
        z = self.rng.standard_normal((p.cycles_per_block, DRAWS_PER_CYCLE))
        rows = np.empty((p.cycles_per_block, N_SCHEDULE_COLS))
        t = self._next_block_start_s
        fractions = (p.rise_fraction, p.hold_fraction, p.release_fraction, p.gap_fraction)
        for k in range(p.cycles_per_block):
            d = [max(0.2 * f, f * (1.0 + p.timing_jitter * z[k, j])) * self.period_s for j, f in enumerate(fractions)]
            target = self.peak_torque_nm * max(0.3, 1.0 + p.amplitude_jitter * z[k, 4])
            cycle_no = len(self.table) + k
            if p.mode == "elbow_pulse":
                muscle, direction = 0, 1.0
            else:  # +1 then -1 in turn: supination (supinator) / pronation (pronator teres), or the trained joint
                direction = 1.0 if cycle_no % 2 == 0 else -1.0
                muscle = muscle_for(p.joint if p.mode == "active_training" else "radioulnar", direction)
            drive = min(1.0, (target / self.max_torque_nm[muscle]) ** (1.0 / self.force_exponent[muscle]))
            if p.mode == "passive":  # relaxed: the schedule keeps its draws, the subject intends nothing
                drive = 0.0
            rows[k] = (t, t + d[0], t + d[0] + d[1], t + d[0] + d[1] + d[2], t + sum(d), drive, muscle, direction)
            t += sum(d)
        self.table = np.vstack([self.table, rows])
        self._next_block_start_s = t + p.rest_s

    def cover_time(self, t_s: float) -> None:
        """Draw blocks until a cycle starts after ``t_s`` (so the drive up to ``t_s`` is final)."""
        while len(self.table) == 0 or self.table[-1, ONSET] <= t_s:
            self._add_block()

    def cover_cycles(self, n_cycles: int) -> None:
        """Draw blocks until at least ``n_cycles`` cycles (plus the next one) exist."""
        while len(self.table) <= n_cycles:
            self._add_block()
