"""The virtual subject: a seeded simulated person producing 3-channel sEMG, muscle torque,
joint angles and a 3-axis handle-force sensor reading (the embedded default data source).

Per sample (:func:`subject_tick`): protocol drive -> first-order activation dynamics (Thelen
2003 form) of six muscles (three with an sEMG channel, three torque-only) -> force = muscle
force curve of the activation delayed by the electromechanical delay -> joint torques
(:func:`muscle_tick`) -> prescribed joint angles -> sEMG = activation-modulated, band-limited
noise whose spectrum slides down with fatigue, plus crosstalk, baseline noise, mains and motion
drift (:func:`emg_tick`) -> the sensor-frame handle force at the current pose
(:func:`handle_force_for_torques`, on ``force_torque.pose_into``) -> the sensor reading (handle
weight, bias, noise, quantisation). In closed loop (:func:`closed_loop_tick`, for a robot plant
that computes the motion and the sensor itself) only the muscle and sEMG kernels run, the
motion drift taking the joint speed from the caller. SI units throughout.

``simulate`` is ``start`` followed by one ``process_block`` over the whole run; ``step`` gives
the numbers of a ``process_block`` of one sample, calling the per-sample kernel on preallocated
buffers; all run the same kernel, so they agree exactly. Random numbers come from numpy
``Generator(PCG64)`` streams spawned from the seed, drawn in the same order whatever the block
size (``step`` takes them from blocks drawn ahead: the Generator gives the same numbers drawn
row by row or in blocks). See ``docs/virtual_subject.md`` for the parameters and sources.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit
from pydantic import Field, model_validator
from scipy import signal

from ..errors import UserInputError
from ..sensing.emg_filter import sos_tick
from ..validated import ValidatedModel
from ..sensing.force_torque import P_WEIGHT as FT_WEIGHT
from ..sensing.force_torque import ForceTorqueConverter, HandleGeometry, elbow_lever_m, pack_params, pose_into
from .protocol import DIRECTION, DRIVE_PEAK, HOLD_END, JOINTS, MUSCLE, MUSCLE_JOINT, MUSCLE_SIGN, MUSCLES, ONSET
from .protocol import PERIOD_END, RELEASE_END, RISE_END, ProtocolConfig, PulseSchedule

N_EMG, N_MUS = 3, 6
EMG_CHANNELS = MUSCLES[:N_EMG]  # biceps, pronator teres, supinator: one sEMG channel each
TORQUE_ONLY_MUSCLES = MUSCLES[N_EMG:]  # triceps, wrist abductors, wrist adductors: no sEMG channel
Vec3 = tuple[float, float, float]

# --- packed parameter layout of the kernels --------------------------------------------------
P_FS, P_TAU_ACT, P_TAU_DEACT, P_TWITCH, P_COACT, P_E_HALF, P_T_REC, P_AMP_GAIN = range(8)
P_MAINS_HZ, P_MODE, P_ALPHA0, P_ALPHA1, P_BETA, P_GAMMA0, P_GAMMA_AMP, P_REF_TORQUE = range(8, 16)
P_SENSOR_SIGMA, P_SENSOR_RES = 16, 17
P_BIAS, P_WEIGHT = 18, 21  # sensor bias (3, N, sensor frame), handle weight m_h g (3, N, in {O})
P_SP_MU, P_TREM_A, P_TREM_HZ = 24, 25, 26  # stretch-reflex velocity sensitivity (s); tremor excitation, Hz
P_Q_REST = 27  # start pose (3, rad): the stretch reflex's angles count from it
N_PAR = 30
MP_TMAX, MP_EXPO, MP_JOINT, MP_SIGN, MP_SP_GAIN, MP_SP_LAMBDA = range(6)  # per muscle (rows of MUSCLES)
N_MP = 6
C_GAIN, C_BASE, C_MAINS_A, C_MAINS_PH, C_DRIFT_REST, C_DRIFT_MOT = range(6)  # per sEMG channel / muscle
N_CHP = 6
S_I, S_K, S_PTR, S_Q0, S_QD = 0, 1, 2, 3, 6  # sample index, cycle pointer, delay-line pointer, q (3), qd (3)
N_ST = 9
M_ACT, M_EFFORT, M_TW1, M_TW2 = range(4)
# Columns of one output row: the muscle part (closed and open loop), then the open-loop part.
O_EMG, O_TAU, O_DRIVE, O_ACT, O_FATIGUE, O_INTENDED, O_DIRECTION = 0, 3, 6, 12, 18, 21, 24
N_OUT_MUSCLE = 25
O_Q, O_FSENS, O_FTRUE, O_HANDLE = 25, 28, 31, 34
N_OUT = 35
N_PHYS = 12  # physiology normals per sample: fresh-spectrum (3), fatigued-spectrum (3), baseline (3), drift (3)
N_WHITE = 15  # open loop: the physiology normals, then sensor noise (3)
MODES = {"elbow_pulse": 0, "radioulnar_alternating": 1, "active_training": 2, "passive": 3}
MODE_TRAINING = 2
NOISE_BLOCK_ROWS = 4096  # samples of normals ``step`` draws at a time
_F64 = np.dtype(np.float64)


def _u(rng: np.random.Generator, lo: float, hi: float, n: int | None = None):
    """Uniform draw(s) as Python floats / tuple."""
    x = rng.uniform(lo, hi, n)
    return float(x) if n is None else tuple(float(v) for v in x)


class SubjectParams(ValidatedModel):
    """Everything about the person (and their electrodes) that differs between subjects.

    Per-muscle tuples are ordered (biceps, pronator teres, supinator), the ``torque_only_*``
    ones (triceps, wrist abductors, wrist adductors); the activation dynamics, EMD, twitch and
    co-activation are shared by all six. Units in the names or SI. Defaults are mid-range
    values; :meth:`draw` draws a subject from a seed.
    """

    max_torque_nm: Vec3 = (60.0, 6.0, 6.0)
    force_exponent: Vec3 = (1.4, 1.4, 1.4)
    tau_act_s: float = Field(0.012, gt=0.0, le=0.1)
    tau_deact_s: float = Field(0.050, gt=0.0, le=0.3)
    emd_s: float = Field(0.060, ge=0.0, le=0.2)
    twitch_tau_s: float = Field(0.0, ge=0.0, le=0.2)
    coactivation: float = Field(0.05, ge=0.0, le=1.0)
    emg_peak_rms_v: Vec3 = (0.7e-3, 0.4e-3, 0.4e-3)
    emg_corner_hz: Vec3 = (130.0, 130.0, 130.0)
    emg_highpass_hz: float = Field(40.0, gt=0.0)
    crosstalk: tuple[Vec3, Vec3, Vec3] = ((1.0, 0.05, 0.05), (0.05, 1.0, 0.05), (0.05, 0.05, 1.0))
    baseline_noise_v: Vec3 = (3e-6, 3e-6, 3e-6)
    mains_amplitude_v: Vec3 = (10e-6, 10e-6, 10e-6)
    mains_phase_rad: Vec3 = (0.0, 0.0, 0.0)
    drift_rest_v: Vec3 = (2e-6, 2e-6, 2e-6)
    drift_motion_v_per_rad_s: Vec3 = (10e-6, 10e-6, 10e-6)
    drift_corner_hz: float = Field(3.0, gt=0.0, le=10.0)
    fatigue_effort_half_s: float = Field(16.0, gt=0.0)
    fatigue_recovery_s: float = Field(240.0, gt=0.0)
    fatigue_amplitude_gain: float = Field(0.45, ge=0.0)
    fatigue_corner_ratio: float = Field(0.5, gt=0.0, le=1.0)
    period_scale: float = Field(1.0, gt=0.0)
    force_scale: float = Field(1.0, gt=0.0)
    sensor_bias_n: Vec3 = (0.0, 0.0, 0.0)
    torque_only_max_torque_nm: Vec3 = (40.0, 11.0, 9.0)
    torque_only_force_exponent: Vec3 = (1.4, 1.4, 1.4)
    # Impairments (docs/virtual_subject.md, "Impairments"); the defaults are a healthy subject and
    # are never drawn by ``draw`` (ewrehab.subject.population draws impaired ones).
    spastic_gain_per_rad: Vec3 = Field((0.0, 0.0, 0.0), description="stretch-reflex excitation per rad beyond the threshold")
    spastic_threshold_rad: Vec3 = Field((0.0, 0.0, 0.0), description="TSRT lambda: stretch past the start pose where the reflex starts when still, rad")
    spastic_velocity_s: float = Field(0.0, ge=0.0, le=1.0, description="TSRT velocity sensitivity mu, s")
    tremor_excitation: float = Field(0.0, ge=0.0, le=0.5, description="peak tremor excitation of each muscle, 0..1")
    tremor_hz: float = Field(5.0, gt=0.0, le=20.0)

    @model_validator(mode="after")
    def _check_ranges(self) -> "SubjectParams":
        if min(self.max_torque_nm + self.torque_only_max_torque_nm) <= 0:
            raise ValueError("max_torque_nm and torque_only_max_torque_nm must be positive")
        if not all(0.3 <= p <= 4.0 for p in self.force_exponent + self.torque_only_force_exponent):
            raise ValueError("force_exponent and torque_only_force_exponent must lie in [0.3, 4]")
        if min(self.emg_corner_hz) * self.fatigue_corner_ratio <= self.emg_highpass_hz:
            raise ValueError("emg_corner_hz * fatigue_corner_ratio must exceed emg_highpass_hz")
        nonneg = (
            self.emg_peak_rms_v + self.baseline_noise_v + self.mains_amplitude_v
            + self.drift_rest_v + self.drift_motion_v_per_rad_s + sum(self.crosstalk, ())
        )  # fmt: skip
        if min(nonneg) < 0:
            raise ValueError("sEMG gains, noise levels and crosstalk must be non-negative")
        if min(self.spastic_gain_per_rad) < 0:
            raise ValueError("spastic_gain_per_rad must be non-negative")
        return self

    @classmethod
    def draw(cls, seed: int = 0, **overrides) -> "SubjectParams":
        """A subject drawn from ``seed`` (fixed draw order, new fields drawn after the older
        ones so that a seed keeps its subject; ``overrides`` replace drawn fields)."""
        rng = _streams(seed)[0]
        off = rng.uniform(0.02, 0.10, 6)
        drawn = dict(
            max_torque_nm=(_u(rng, 45.0, 75.0), _u(rng, 4.0, 8.0), _u(rng, 4.0, 8.0)),
            force_exponent=_u(rng, 1.2, 1.6, 3),
            tau_act_s=_u(rng, 0.010, 0.015),
            tau_deact_s=_u(rng, 0.040, 0.060),
            emd_s=_u(rng, 0.050, 0.070),
            coactivation=_u(rng, 0.02, 0.08),
            emg_peak_rms_v=(_u(rng, 0.4e-3, 1.0e-3), _u(rng, 0.2e-3, 0.6e-3), _u(rng, 0.2e-3, 0.6e-3)),
            emg_corner_hz=_u(rng, 110.0, 150.0, 3),
            crosstalk=(
                (1.0, float(off[0]), float(off[1])),
                (float(off[2]), 1.0, float(off[3])),
                (float(off[4]), float(off[5]), 1.0),
            ),
            baseline_noise_v=_u(rng, 2e-6, 5e-6, 3),
            mains_amplitude_v=_u(rng, 5e-6, 20e-6, 3),
            mains_phase_rad=_u(rng, 0.0, 2.0 * math.pi, 3),
            drift_rest_v=_u(rng, 1e-6, 3e-6, 3),
            drift_motion_v_per_rad_s=_u(rng, 5e-6, 15e-6, 3),
            fatigue_effort_half_s=_u(rng, 12.0, 20.0),
            fatigue_recovery_s=_u(rng, 180.0, 300.0),
            fatigue_amplitude_gain=_u(rng, 0.3, 0.6),
            fatigue_corner_ratio=_u(rng, 0.45, 0.55),
            period_scale=_u(rng, 0.9, 1.1),
            force_scale=_u(rng, 0.8, 1.2),
            sensor_bias_n=tuple(float(v) for v in rng.normal(0.0, 0.3, 3)),
            torque_only_max_torque_nm=(_u(rng, 30.0, 50.0), _u(rng, 8.0, 14.0), _u(rng, 6.0, 12.0)),
            torque_only_force_exponent=_u(rng, 1.2, 1.6, 3),
        )
        drawn.update(overrides)
        return cls(**drawn)


class SetupConfig(ValidatedModel):
    """The lab: handle geometry, mains frequency and the force sensor (not drawn per subject)."""

    geometry: HandleGeometry = Field(default_factory=HandleGeometry)
    mains_hz: float = Field(50.0, gt=0.0)
    sensor_noise_n: float = Field(0.05, ge=0.0)
    sensor_resolution_n: float = Field(0.02, ge=0.0)


class _Normals:
    """Standard normals for the kernels, one row per sample, the columns taken side by side from
    ``streams`` [(generator, width), ...]. :meth:`row` hands them out from blocks of
    ``NOISE_BLOCK_ROWS`` drawn ahead, :meth:`take` the rest of the block then fresh draws; numpy's
    Generator draws the same numbers in blocks as row by row, so the stream is unchanged."""

    def __init__(self, streams: list[tuple[np.random.Generator, int]]) -> None:
        self.streams = streams
        self.block = np.empty((0, sum(k for _, k in streams)))
        self.pos = 0

    def _draw(self, n: int) -> np.ndarray:
        if len(self.streams) == 1:
            rng, k = self.streams[0]
            return rng.standard_normal((n, k))
        w = np.empty((n, self.block.shape[1]))
        c = 0
        for rng, k in self.streams:
            w[:, c : c + k] = rng.standard_normal((n, k))
            c += k
        return w

    def row(self) -> np.ndarray:
        """The next sample's normals (a view of the block: read, never write)."""
        if self.pos == self.block.shape[0]:
            self.block, self.pos = self._draw(NOISE_BLOCK_ROWS), 0
        self.pos += 1
        return self.block[self.pos - 1]

    def take(self, n: int) -> np.ndarray:
        """The next ``n`` samples' normals, (n, width)."""
        k = min(n, self.block.shape[0] - self.pos)
        head = self.block[self.pos : self.pos + k]
        self.pos += k
        if k == n:
            return head
        return self._draw(n) if k == 0 else np.concatenate([head, self._draw(n - k)])


def _joint_velocities(qd, n: int) -> np.ndarray:
    """``qd`` (rad/s: (3,) held, (n, 3) per sample, None = still) as a checked (n, 3) array."""
    v = np.zeros((n, 3))
    if qd is not None:
        qd = np.asarray(qd, dtype=np.float64)
        if qd.shape not in ((3,), (n, 3)):
            raise UserInputError(f"qd must have shape (3,) or ({n}, 3) (joint velocities, rad/s), got {qd.shape}")
        v[:] = qd
        if not np.isfinite(v).all():
            raise UserInputError("qd must be finite (joint velocities, rad/s)")
    return v


def _streams(seed: int) -> list[np.random.Generator]:
    """Independent PCG64 streams: subject draw, protocol schedule, physiology noise, sensor noise."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise UserInputError(f"seed must be a non-negative integer, got {seed!r}")
    return [np.random.Generator(np.random.PCG64(s)) for s in np.random.SeedSequence(seed).spawn(4)]


# --- kernels ---------------------------------------------------------------------------------


@njit(cache=True, nogil=True)
def pulse_drive(sched: np.ndarray, st: np.ndarray, t: float) -> tuple[float, int]:
    """Intended drive (0..1) at time t (s) and the pulse's primary muscle (-1 between pulses);
    advances the cycle pointer ``st[S_K]``."""
    k = int(st[S_K])
    m = sched.shape[0]
    while k < m and t >= sched[k, RELEASE_END]:
        k += 1
    st[S_K] = k
    if k == m or t < sched[k, ONSET]:
        return 0.0, -1
    if t < sched[k, RISE_END]:
        x = (t - sched[k, ONSET]) / (sched[k, RISE_END] - sched[k, ONSET])
        shape = 0.5 - 0.5 * math.cos(math.pi * x)
    elif t < sched[k, HOLD_END]:
        shape = 1.0
    else:
        x = (t - sched[k, HOLD_END]) / (sched[k, RELEASE_END] - sched[k, HOLD_END])
        shape = 0.5 + 0.5 * math.cos(math.pi * x)
    return sched[k, DRIVE_PEAK] * shape, int(sched[k, MUSCLE])


@njit(cache=True, nogil=True)
def handle_force_for_torques(ftp: np.ndarray, q: np.ndarray, tau: np.ndarray, f: np.ndarray, RS: np.ndarray) -> float:
    """Minimum-norm sensor-frame force ``f`` (3, N) at P' whose elbow and radioulnar torques
    are tau[0] and tau[2] (N m) at q (rad), the wrist left free; fills the sensor rotation
    ``RS`` (3, 3) and returns the elbow lever (m).

    The wrist row is left out because the robot's wrist is not driven in this model and, at
    gamma + theta = k pi/2, a 3-axis force at P' cannot set wrist and radioulnar torques
    independently (``sensor_force_for_torques`` is the same map when the system is consistent).
    """
    T = np.empty((3, 3))
    opp = np.empty(3)
    pose_into(ftp, q, T, RS, opp)
    # f = A^T (A A^T)^-1 tau_er with A = rows (elbow, radioulnar) of T.
    g00 = g01 = g11 = 0.0
    for j in range(3):
        g00 += T[0, j] * T[0, j]
        g01 += T[0, j] * T[2, j]
        g11 += T[2, j] * T[2, j]
    det = g00 * g11 - g01 * g01
    y0 = (g11 * tau[0] - g01 * tau[2]) / det
    y1 = (g00 * tau[2] - g01 * tau[0]) / det
    for j in range(3):
        f[j] = T[0, j] * y0 + T[2, j] * y1
    return math.hypot(opp[1], opp[2])


@njit(cache=True, nogil=True)
def involuntary_excitation(par, mp, st, j, tremor):
    """Excitation (0..) of muscle ``j`` that the subject does not intend, from the joint state of
    the previous sample (``st[S_Q0]`` rad, ``st[S_QD]`` rad/s): the stretch reflex of the tonic
    stretch reflex threshold model (Feldman; Levin & Feldman 1994), gain * [x - lambda + mu v]+
    with x, v the muscle's stretch angle past the start pose and its stretch velocity, and the
    tremor ``tremor`` = A sin(2 pi f t) on the muscles that pull their joint in its sign."""
    k = int(mp[j, MP_JOINT])
    s = mp[j, MP_SIGN]
    e = 0.0
    g = mp[j, MP_SP_GAIN]
    if g > 0.0:
        x = -s * (st[S_Q0 + k] - par[P_Q_REST + k])
        r = g * (x - mp[j, MP_SP_LAMBDA] - s * par[P_SP_MU] * st[S_QD + k])
        if r > 0.0:
            e += r
    if s * tremor > 0.0:
        e += s * tremor
    return e


@njit(cache=True, nogil=True)
def muscle_tick(par, mp, sched, st, mus, buf, out):
    """Drive, activation, fatigue and joint torques of the six muscles at sample ``st[S_I]``;
    mutates the state arrays and writes the columns O_TAU (N m), O_DRIVE, O_ACT (6 each),
    O_FATIGUE (sEMG muscles), O_INTENDED (N m) and O_DIRECTION of ``out``."""
    dt = 1.0 / par[P_FS]
    t = st[S_I] * dt
    u_int, prim = pulse_drive(sched, st, t)
    # co-activation reaches the other sEMG muscles, in active training all other muscles
    spread = N_MUS if par[P_MODE] == MODE_TRAINING else N_EMG
    # activation dynamics (Thelen 2003), fatigue (accumulated effort), delay line of the EMD
    L = buf.shape[1]
    ptr = int(st[S_PTR])
    rd = (ptr + 1) % L
    tremor = par[P_TREM_A] * math.sin(2.0 * math.pi * par[P_TREM_HZ] * t) if par[P_TREM_A] > 0.0 else 0.0
    for j in range(N_MUS):
        if j == prim:
            u = u_int
        elif j < spread:
            u = par[P_COACT] * u_int
        else:
            u = 0.0
        extra = involuntary_excitation(par, mp, st, j, tremor)
        if extra > 0.0:
            u = min(1.0, u + extra)
        a = mus[M_ACT, j]
        if u > a:
            tau = par[P_TAU_ACT] * (0.5 + 1.5 * a)
        else:
            tau = par[P_TAU_DEACT] / (0.5 + 1.5 * a)
        a += (u - a) * (1.0 - math.exp(-dt / tau))
        mus[M_ACT, j] = a
        buf[j, ptr] = a
        out[O_DRIVE + j] = u
        out[O_ACT + j] = a
        if j < N_EMG:
            mus[M_EFFORT, j] += dt * (a - mus[M_EFFORT, j] / par[P_T_REC])
            out[O_FATIGUE + j] = mus[M_EFFORT, j] / (mus[M_EFFORT, j] + par[P_E_HALF])
    st[S_PTR] = rd
    # muscle force curve of the delayed (optionally twitch-filtered) activation -> joint torques
    for k in range(3):
        out[O_TAU + k] = 0.0
        out[O_INTENDED + k] = 0.0
    for j in range(N_MUS):
        ad = buf[j, rd]
        if par[P_TWITCH] > 0.0:
            c = 1.0 - math.exp(-dt / par[P_TWITCH])
            mus[M_TW1, j] += c * (ad - mus[M_TW1, j])
            mus[M_TW2, j] += c * (mus[M_TW1, j] - mus[M_TW2, j])
            ad = mus[M_TW2, j]
        force = mp[j, MP_TMAX] * ad ** mp[j, MP_EXPO] if ad > 0.0 else 0.0
        out[O_TAU + int(mp[j, MP_JOINT])] += mp[j, MP_SIGN] * force
    # intention: the steady torque of the primary muscle's drive, on its joint
    if prim >= 0:
        out[O_INTENDED + int(mp[prim, MP_JOINT])] = mp[prim, MP_SIGN] * mp[prim, MP_TMAX] * u_int ** mp[prim, MP_EXPO]
        out[O_DIRECTION] = mp[prim, MP_SIGN]
    else:
        out[O_DIRECTION] = 0.0


@njit(cache=True, nogil=True)
def emg_tick(par, chp, xtalk, sos_fr, sos_fa, sos_dr, st, mus, z_fr, z_fa, z_dr, w, speed, out):
    """The three sEMG channels (V) at sample ``st[S_I]`` into ``out[O_EMG:O_EMG + 3]`` from the
    activations and fatigue :func:`muscle_tick` left: per-muscle sources, crosstalk, baseline
    noise, mains, motion drift at joint speed ``speed`` (rad/s); ``w`` holds 12 normals."""
    t = st[S_I] * (1.0 / par[P_FS])
    src = np.empty(3)
    for j in range(3):
        phi = out[O_FATIGUE + j]
        y1 = sos_tick(sos_fr[j], z_fr[j], w[j])
        y2 = sos_tick(sos_fa[j], z_fa[j], w[3 + j])
        amp = chp[j, C_GAIN] * mus[M_ACT, j] * (1.0 + par[P_AMP_GAIN] * phi)
        src[j] = amp * (math.sqrt(1.0 - phi) * y1 + math.sqrt(phi) * y2)
    for c in range(3):
        e = 0.0
        for j in range(3):
            e += xtalk[c, j] * src[j]
        e += chp[c, C_BASE] * w[6 + c]
        e += chp[c, C_MAINS_A] * math.sin(2.0 * math.pi * par[P_MAINS_HZ] * t + chp[c, C_MAINS_PH])
        d = sos_tick(sos_dr, z_dr[c], w[9 + c])
        e += (chp[c, C_DRIFT_REST] + chp[c, C_DRIFT_MOT] * speed) * d
        out[O_EMG + c] = e


@njit(cache=True, nogil=True)
def subject_tick(par, mp, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, out):
    """One open-loop sample of the person and the force sensor; mutates the state arrays and
    writes the output row ``out`` (columns ``O_*``: the muscle part of :func:`muscle_tick` and
    :func:`emg_tick`, then q rad, sensor reading N, true handle force N, elbow-equivalent handle
    force N). ``w`` holds 15 standard-normal numbers for this sample."""
    fs = par[P_FS]
    muscle_tick(par, mp, sched, st, mus, buf, out)
    tau_j = out[O_TAU : O_TAU + 3]
    # prescribed kinematics following the normalised force
    q = np.empty(3)
    if par[P_MODE] == 0.0:
        n = min(1.0, max(0.0, tau_j[0] / par[P_REF_TORQUE]))
        q[0] = par[P_ALPHA0] + (par[P_ALPHA1] - par[P_ALPHA0]) * n
        q[2] = par[P_GAMMA0]
    else:
        n = min(1.0, max(-1.0, tau_j[2] / par[P_REF_TORQUE]))
        q[0] = par[P_ALPHA0]
        q[2] = par[P_GAMMA0] + par[P_GAMMA_AMP] * n
    q[1] = par[P_BETA]
    speed = 0.0
    for j in range(3):
        d = q[j] - st[S_Q0 + j]
        speed += d * d
        st[S_Q0 + j] = q[j]
        st[S_QD + j] = d * fs
        out[O_Q + j] = q[j]
    speed = math.sqrt(speed) * fs
    emg_tick(par, chp, xtalk, sos_fr, sos_fa, sos_dr, st, mus, z_fr, z_fa, z_dr, w, speed, out)
    # handle force at the sensor and the sensor reading (handle weight + bias + noise, quantised)
    f = np.empty(3)
    RS = np.empty((3, 3))
    lever = handle_force_for_torques(ftp, q, tau_j, f, RS)
    out[O_HANDLE] = tau_j[0] / lever
    res = par[P_SENSOR_RES]
    for c in range(3):
        weight = RS[0, c] * par[P_WEIGHT] + RS[1, c] * par[P_WEIGHT + 1] + RS[2, c] * par[P_WEIGHT + 2]
        v = f[c] + weight + par[P_BIAS + c] + par[P_SENSOR_SIGMA] * w[12 + c]
        out[O_FTRUE + c] = f[c]
        out[O_FSENS + c] = res * math.floor(v / res + 0.5) if res > 0.0 else v
    st[S_I] += 1.0


@njit(cache=True, nogil=True)
def subject_block(par, mp, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, out):
    """Run :func:`subject_tick` over ``w`` (n, 15) into ``out`` (n, N_OUT)."""
    for i in range(w.shape[0]):
        subject_tick(par, mp, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w[i], out[i])


@njit(cache=True, nogil=True)
def closed_loop_tick(par, mp, chp, xtalk, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, qd, out):
    """One closed-loop sample: muscles and sEMG only (the plant moves the joints and reads the
    sensor). ``qd`` (3, rad/s) is the joint velocity for the motion drift, ``w`` 12 normals;
    writes the muscle part ``out[:N_OUT_MUSCLE]``."""
    muscle_tick(par, mp, sched, st, mus, buf, out)
    speed = math.sqrt(qd[0] * qd[0] + qd[1] * qd[1] + qd[2] * qd[2])
    emg_tick(par, chp, xtalk, sos_fr, sos_fa, sos_dr, st, mus, z_fr, z_fa, z_dr, w, speed, out)
    dt = 1.0 / par[P_FS]
    for j in range(3):  # the joint state the next sample's reflex sees: qd given, q integrated from it
        st[S_Q0 + j] += qd[j] * dt
        st[S_QD + j] = qd[j]
    st[S_I] += 1.0


@njit(cache=True, nogil=True)
def closed_loop_block(par, mp, chp, xtalk, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, qd, out):
    """Run :func:`closed_loop_tick` over ``w`` (n, 12) and ``qd`` (n, 3) into ``out`` (n, N_OUT_MUSCLE)."""
    for i in range(w.shape[0]):
        closed_loop_tick(par, mp, chp, xtalk, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w[i], qd[i], out[i])


@njit(cache=True, nogil=True)
def elbow_lever_block(ftp: np.ndarray, Q: np.ndarray, out: np.ndarray) -> None:
    """Elbow lever (m) at each row of Q (n, 3, rad)."""
    T = np.empty((3, 3))
    RS = np.empty((3, 3))
    opp = np.empty(3)
    for i in range(Q.shape[0]):
        pose_into(ftp, Q[i], T, RS, opp)
        out[i] = math.hypot(opp[1], opp[2])


# --- design helpers --------------------------------------------------------------------------


def _unit_gain(sos: np.ndarray, fs_hz: float) -> np.ndarray:
    """Scale ``sos`` so that unit white noise comes out with unit variance."""
    n = int(max(4096, 20 * fs_hz))
    imp = np.zeros(n)
    imp[0] = 1.0
    g = math.sqrt(float(np.sum(signal.sosfilt(sos, imp) ** 2)))
    out = sos.copy()
    out[0, :3] /= g
    return out


def emg_shape_sos(corner_hz: float, highpass_hz: float, fs_hz: float) -> np.ndarray:
    """Unit-variance sEMG spectrum shaper: 2nd-order high-pass, 2nd-order low-pass at
    ``corner_hz``, 4th-order anti-alias low-pass at min(450 Hz, 0.45 fs)."""
    nyq = 0.5 * fs_hz
    if not 0 < highpass_hz < corner_hz < nyq:
        raise UserInputError(f"sEMG spectrum corners {highpass_hz:g}/{corner_hz:g} Hz do not fit below Nyquist {nyq:g} Hz")
    sos = np.vstack(
        [
            signal.butter(2, highpass_hz, "highpass", fs=fs_hz, output="sos"),
            signal.butter(2, corner_hz, "lowpass", fs=fs_hz, output="sos"),
            signal.butter(4, min(450.0, 0.45 * fs_hz), "lowpass", fs=fs_hz, output="sos"),
        ]
    )
    return np.ascontiguousarray(_unit_gain(sos, fs_hz))


# --- results -----------------------------------------------------------------------------------


def _cycles_in(tab: np.ndarray, t0_s: float, t1_s: float) -> list[tuple[float, float, int]]:
    """Pulses of the schedule table ``tab`` with t0_s <= onset < t1_s as (onset_s, offset_s, direction)."""
    sel = (tab[:, ONSET] >= t0_s) & (tab[:, ONSET] < t1_s)
    return [(float(r[ONSET]), float(r[RELEASE_END]), int(r[DIRECTION])) for r in tab[sel]]


def _columns(c: int, k: int) -> property:
    """Columns c .. c + k - 1 of a sample's output row, as a view."""
    return property(lambda self: self._row[c : c + k])


class SubjectSample:
    """One tick of the virtual subject (units and meaning as in :class:`SubjectRecording`): ``t``
    (s) and named views of the tick's own output row (columns ``O_*``)."""

    __slots__ = ("t", "_row")

    def __init__(self, t: float, row: np.ndarray) -> None:
        self.t, self._row = t, row

    emg = _columns(O_EMG, 3)
    force_sensor = _columns(O_FSENS, 3)
    q = _columns(O_Q, 3)
    tau_muscle = _columns(O_TAU, 3)
    force_true = _columns(O_FTRUE, 3)
    drive = _columns(O_DRIVE, 3)
    activation = _columns(O_ACT, 3)
    fatigue = _columns(O_FATIGUE, 3)

    @property
    def handle_force(self) -> float:
        return float(self._row[O_HANDLE])


@dataclass
class SubjectRecording:
    """A run of the virtual subject; arrays are (n,) or (n, 3), SI units.

    ``emg`` (V) columns follow ``emg_channels``. ``force_sensor`` is the raw sensor reading in the
    sensor frame (N): the subject's handle force plus the handle weight at the pose, the sensor
    bias and noise, quantised. ``force_true`` is the subject's handle force alone (N, sensor
    frame). ``q`` are the joint angles (alpha elbow, beta wrist, gamma radioulnar; rad),
    ``tau_muscle`` the true joint torques of the muscles (N m, same order; the wrist is not
    driven, 0). ``handle_force`` is the true elbow-equivalent tangential handle force
    tau_elbow / elbow lever (N). ``drive``, ``activation`` and ``fatigue`` are per muscle (0..1).
    ``cycles`` lists the intended pulses as (onset_s, offset_s, direction) of the neural drive
    (+1 elbow flexion or supination, -1 pronation).
    """

    fs_hz: float
    t: np.ndarray
    emg: np.ndarray
    force_sensor: np.ndarray
    q: np.ndarray
    tau_muscle: np.ndarray
    handle_force: np.ndarray
    force_true: np.ndarray
    drive: np.ndarray
    activation: np.ndarray
    fatigue: np.ndarray
    cycles: list[tuple[float, float, int]]
    geometry: HandleGeometry
    emg_channels: tuple[str, str, str] = EMG_CHANNELS

    def measured_elbow_force(self) -> np.ndarray:
        """Elbow-equivalent handle force (N) read from the noisy sensor vector, as acquisition
        software would: tared on the rest before the first pulse (no tare if there is none),
        handle weight removed, then (row 0 of ``torque_matrix`` @ f) / elbow lever."""
        conv = ForceTorqueConverter(self.geometry)
        first = self.cycles[0][0] if self.cycles else np.inf
        rest = self.t < first
        if np.any(rest):
            conv.tare(self.force_sensor[rest], self.q[rest])
        tau = conv.process_block(self.force_sensor, self.q)
        lever = np.empty(len(self.q))
        elbow_lever_block(pack_params(self.geometry), np.ascontiguousarray(self.q), lever)
        return tau[:, 0] / lever

    def to_frame(self):
        """The recording as it would sit on disk: a pandas DataFrame, SI units in the names;
        ``force_n`` is :meth:`measured_elbow_force`, ``fx_n``..``fz_n`` the raw sensor axes."""
        import pandas as pd

        return pd.DataFrame(
            {
                "time_s": self.t,
                "biceps_v": self.emg[:, 0],
                "pronator_teres_v": self.emg[:, 1],
                "supinator_v": self.emg[:, 2],
                "force_n": self.measured_elbow_force(),
                "fx_n": self.force_sensor[:, 0],
                "fy_n": self.force_sensor[:, 1],
                "fz_n": self.force_sensor[:, 2],
                "alpha_rad": self.q[:, 0],
                "beta_rad": self.q[:, 1],
                "gamma_rad": self.q[:, 2],
            }
        )


class ClosedLoopSample:
    """One closed-loop tick (units and meaning as in :class:`ClosedLoopRecording`): ``t`` (s),
    ``intent_direction`` and named views of the tick's own output row; ``cycles`` (the pulses
    starting in this tick) is read off the schedule table when asked for."""

    __slots__ = ("t", "intent_direction", "_row", "_table", "_t_end")

    def __init__(self, t: float, row: np.ndarray, table: np.ndarray, t_end: float) -> None:
        self.t, self._row, self._table, self._t_end = t, row, table, t_end
        self.intent_direction = int(row[O_DIRECTION])

    emg = _columns(O_EMG, 3)
    tau_muscle = _columns(O_TAU, 3)
    drive = _columns(O_DRIVE, N_MUS)
    activation = _columns(O_ACT, N_MUS)
    fatigue = _columns(O_FATIGUE, N_EMG)
    intended_torque = _columns(O_INTENDED, 3)

    @property
    def cycles(self) -> list[tuple[float, float, int]]:
        return _cycles_in(self._table, self.t, self._t_end)


@dataclass
class ClosedLoopRecording:
    """The subject's side of a closed-loop run (the plant owns motion and force sensor).

    ``emg`` (n, 3, V) follows ``emg_channels``; ``tau_muscle`` (n, 3, N m) are the muscle
    torques on (elbow, wrist, radioulnar), positive = flexion / abduction (radial deviation) /
    supination; ``drive`` and ``activation`` (n, 6, 0..1) follow ``muscles``; ``fatigue``
    (n, 3) is that of the sEMG muscles. ``intended_torque`` (n, 3, N m) is the joint torque the
    subject intends: the steady torque of the primary muscle's drive, on its joint (no
    co-activation, dynamics or EMD). ``intent_direction`` (n,) is the pulse in progress (+1,
    -1; 0 outside pulses). ``cycles`` lists the intended pulses starting in this block as
    (onset_s, offset_s, direction).
    """

    fs_hz: float
    t: np.ndarray
    emg: np.ndarray
    tau_muscle: np.ndarray
    drive: np.ndarray
    activation: np.ndarray
    fatigue: np.ndarray
    intended_torque: np.ndarray
    intent_direction: np.ndarray
    cycles: list[tuple[float, float, int]]
    emg_channels: tuple[str, str, str] = EMG_CHANNELS
    muscles: tuple[str, ...] = MUSCLES


# --- the subject -------------------------------------------------------------------------------


class VirtualSubject:
    """Seeded, deterministic simulated subject; streaming (``start``/``step``/``process_block``)
    and batch (``simulate``) forms run the same kernel, so they agree exactly.

    ``seed`` drives the subject draw (unless ``params`` is given), the jitter of the pulse
    schedule and all noise. The protocol's nominal peak (``peak_force_n`` at the handle in the
    elbow mode, ``peak_torque_nm`` in the radioulnar mode, the joint's ``training_torque_nm``
    in active training) is scaled by ``params.force_scale``.

    ``start(fs, closed_loop=True)`` runs the subject against an external plant (required for
    ``mode="active_training"``): ``step(qd)`` / ``process_block(n, qd)`` then return
    :class:`ClosedLoopSample` / :class:`ClosedLoopRecording` (sEMG, muscle torques, drive,
    activation, intention) and prescribe no angles and synthesise no sensor reading;
    ``step_arrays(qd)`` is the same step returning only reused (emg, tau_muscle) buffers and
    the intended direction, for a per-tick session loop.
    """

    def __init__(
        self,
        seed: int = 0,
        params: SubjectParams | None = None,
        protocol: ProtocolConfig | None = None,
        setup: SetupConfig | None = None,
    ) -> None:
        self.seed = seed
        self.params = params if params is not None else SubjectParams.draw(seed)
        self.protocol = protocol if protocol is not None else ProtocolConfig()
        self.setup = setup if setup is not None else SetupConfig()
        self.fs_hz: float | None = None

    def rest_pose(self) -> np.ndarray:
        """Joint angles (rad) at rest for the protocol."""
        p = self.protocol
        return np.deg2rad([p.alpha_start_deg, p.beta_deg, p.gamma_deg])

    def reference_torque_nm(self) -> float:
        """Nominal peak torque (N m) of a pulse's primary muscle for this subject and protocol;
        the prescribed joint excursion is reached at this torque."""
        p = self.protocol
        if p.mode == "elbow_pulse":
            return p.peak_force_n * elbow_lever_m(self.rest_pose(), self.setup.geometry) * self.params.force_scale
        if p.mode == "active_training":
            return p.training_torque_nm[JOINTS.index(p.joint)] * self.params.force_scale
        return p.peak_torque_nm * self.params.force_scale

    def start(self, fs_hz: float = 1000.0, closed_loop: bool = False) -> None:
        """Reset to the beginning of the run (rested subject, t = 0) at sampling rate ``fs_hz``;
        ``closed_loop`` leaves motion and force sensor to an external plant."""
        if not (math.isfinite(fs_hz) and fs_hz > 0):
            raise UserInputError(f"sampling rate must be positive, got {fs_hz} Hz")
        sp, su, pr = self.params, self.setup, self.protocol
        if pr.mode in ("active_training", "passive") and not closed_loop:
            raise UserInputError(f"{pr.mode} needs a plant to move the joint: start(fs_hz, closed_loop=True)")
        _, rng_sched, rng_phys, rng_sensor = _streams(self.seed)
        q0 = self.rest_pose()
        ref = self.reference_torque_nm()
        mp = np.empty((N_MUS, N_MP))
        mp[:, MP_TMAX] = sp.max_torque_nm + sp.torque_only_max_torque_nm
        mp[:, MP_EXPO] = sp.force_exponent + sp.torque_only_force_exponent
        mp[:, MP_JOINT], mp[:, MP_SIGN] = MUSCLE_JOINT, MUSCLE_SIGN
        mp[:, MP_SP_GAIN], mp[:, MP_SP_LAMBDA] = sp.spastic_gain_per_rad + (0.0,) * 3, sp.spastic_threshold_rad + (0.0,) * 3
        self.schedule = PulseSchedule(pr, rng_sched, sp.period_scale, ref, mp[:, MP_TMAX], mp[:, MP_EXPO])
        ftp = pack_params(su.geometry)
        par = np.zeros(N_PAR)
        par[P_FS] = fs_hz
        par[P_TAU_ACT], par[P_TAU_DEACT], par[P_TWITCH] = sp.tau_act_s, sp.tau_deact_s, sp.twitch_tau_s
        par[P_COACT], par[P_E_HALF], par[P_T_REC] = sp.coactivation, sp.fatigue_effort_half_s, sp.fatigue_recovery_s
        par[P_AMP_GAIN], par[P_MAINS_HZ], par[P_MODE] = sp.fatigue_amplitude_gain, su.mains_hz, MODES[pr.mode]
        par[P_ALPHA0], par[P_ALPHA1] = q0[0], math.radians(pr.alpha_end_deg)
        par[P_BETA], par[P_GAMMA0], par[P_GAMMA_AMP] = q0[1], q0[2], math.radians(pr.gamma_amplitude_deg)
        par[P_REF_TORQUE] = ref
        par[P_SENSOR_SIGMA], par[P_SENSOR_RES] = su.sensor_noise_n, su.sensor_resolution_n
        par[P_BIAS : P_BIAS + 3] = sp.sensor_bias_n
        par[P_WEIGHT : P_WEIGHT + 3] = ftp[FT_WEIGHT]
        par[P_SP_MU], par[P_TREM_A], par[P_TREM_HZ] = sp.spastic_velocity_s, sp.tremor_excitation, sp.tremor_hz
        par[P_Q_REST : P_Q_REST + 3] = q0
        chp = np.zeros((N_EMG, N_CHP))
        chp[:, C_GAIN], chp[:, C_BASE], chp[:, C_MAINS_A] = sp.emg_peak_rms_v, sp.baseline_noise_v, sp.mains_amplitude_v
        chp[:, C_MAINS_PH], chp[:, C_DRIFT_REST] = sp.mains_phase_rad, sp.drift_rest_v
        chp[:, C_DRIFT_MOT] = sp.drift_motion_v_per_rad_s
        if not su.mains_hz < 0.5 * fs_hz:
            raise UserInputError(f"mains at {su.mains_hz:g} Hz is above Nyquist at fs={fs_hz:g} Hz")
        if not sp.drift_corner_hz < 0.5 * fs_hz:
            raise UserInputError(f"drift corner {sp.drift_corner_hz:g} Hz is above Nyquist at fs={fs_hz:g} Hz")
        fresh = [emg_shape_sos(c, sp.emg_highpass_hz, fs_hz) for c in sp.emg_corner_hz]
        tired = [emg_shape_sos(c * sp.fatigue_corner_ratio, sp.emg_highpass_hz, fs_hz) for c in sp.emg_corner_hz]
        self._sos_fr, self._sos_fa = np.stack(fresh), np.stack(tired)
        self._sos_dr = _unit_gain(signal.butter(2, sp.drift_corner_hz, "lowpass", fs=fs_hz, output="sos"), fs_hz)
        self._par, self._mp, self._chp, self._ftp = par, mp, chp, ftp
        self._xtalk = np.ascontiguousarray(np.array(sp.crosstalk, dtype=np.float64))
        self._st = np.zeros(N_ST)
        self._st[S_Q0 : S_Q0 + 3] = q0
        self._mus = np.zeros((4, N_MUS))
        self._buf = np.zeros((N_MUS, int(round(sp.emd_s * fs_hz)) + 1))
        self._z_fr = np.zeros((3, self._sos_fr.shape[1], 2))
        self._z_fa = np.zeros((3, self._sos_fa.shape[1], 2))
        self._z_dr = np.zeros((3, self._sos_dr.shape[0], 2))
        self.closed_loop = bool(closed_loop)
        self.fs_hz = float(fs_hz)
        if self.closed_loop:
            self._noise = _Normals([(rng_phys, N_PHYS)])
            self._row = np.empty(N_OUT_MUSCLE)
        else:
            self._noise = _Normals([(rng_phys, N_PHYS), (rng_sensor, N_WHITE - N_PHYS)])
            self._row = np.empty(N_OUT)
        self._emg_out, self._tau_out = self._row[O_EMG : O_EMG + 3], self._row[O_TAU : O_TAU + 3]
        self._zero3 = np.zeros(3)
        self._cover(0.0)

    def _cover(self, t_s: float) -> None:
        """Draw the schedule past ``t_s`` (s) and hand its contiguous table to the kernels' argument
        tuple; the per-sample paths call this only once ``t_s`` reaches ``_horizon_s``, the last
        onset drawn, so the table is re-copied only when the schedule grew."""
        self.schedule.cover_time(t_s)
        self._sched = np.ascontiguousarray(self.schedule.table)
        self._horizon_s = float(self._sched[-1, ONSET])
        head = (self._par, self._mp, self._chp, self._xtalk) + (() if self.closed_loop else (self._ftp,))
        self._args = head + (
            self._sched, self._sos_fr, self._sos_fa, self._sos_dr, self._st, self._mus, self._buf,
            self._z_fr, self._z_fa, self._z_dr,
        )  # fmt: skip

    @property
    def n_samples_done(self) -> int:
        """Samples produced since ``start``."""
        return int(self._st[S_I]) if self.fs_hz is not None else 0

    def cycles_until(self, t_s: float) -> list[tuple[float, float, int]]:
        """The intended pulses (onset_s, offset_s, direction) starting before ``t_s`` (s) of the
        run begun by ``start`` (drawing the schedule ahead changes nothing)."""
        if self.fs_hz is None:
            raise UserInputError("call start() before asking for the cycles")
        self.schedule.cover_time(t_s)
        return _cycles_in(self.schedule.table, -math.inf, t_s)

    def pulse_end_s(self, n_cycles: int) -> float:
        """Offset (s, end of the release) of the ``n_cycles``-th intended pulse of the run."""
        if self.fs_hz is None:
            raise UserInputError("call start() before asking for the cycles")
        if n_cycles < 1:
            raise UserInputError(f"n_cycles must be >= 1, got {n_cycles}")
        self.schedule.cover_cycles(n_cycles)
        return float(self.schedule.table[n_cycles - 1, RELEASE_END])

    def process_block(self, n: int, qd: np.ndarray | None = None) -> SubjectRecording | ClosedLoopRecording:
        """The next ``n`` samples; state carries over to the next call. In closed loop ``qd``
        (rad/s, (3,) held or (n, 3) per sample; None = still) is the joint velocity the
        motion drift of the sEMG follows; open loop takes the prescribed angles' speed."""
        if self.fs_hz is None:
            raise UserInputError("call start() before step() or process_block()")
        if n < 0:
            raise UserInputError(f"number of samples must be >= 0, got {n}")
        if qd is not None and not self.closed_loop:
            raise UserInputError("qd is taken in closed loop only: start(fs_hz, closed_loop=True)")
        i0, fs = self.n_samples_done, self.fs_hz
        t_end = (i0 + n) / fs
        if t_end >= self._horizon_s:
            self._cover(t_end)
        cycles = _cycles_in(self._sched, i0 / fs, t_end)
        if self.closed_loop:
            v = _joint_velocities(qd, n)
            out = np.empty((n, N_OUT_MUSCLE))
            closed_loop_block(*self._args, self._noise.take(n), v, out)
            cols = lambda c, k: np.ascontiguousarray(out[:, c : c + k])  # noqa: E731
            return ClosedLoopRecording(
                fs_hz=fs,
                t=np.arange(i0, i0 + n) / fs,
                emg=cols(O_EMG, 3),
                tau_muscle=cols(O_TAU, 3),
                drive=cols(O_DRIVE, N_MUS),
                activation=cols(O_ACT, N_MUS),
                fatigue=cols(O_FATIGUE, N_EMG),
                intended_torque=cols(O_INTENDED, 3),
                intent_direction=out[:, O_DIRECTION].astype(np.int64),
                cycles=cycles,
            )
        out = np.empty((n, N_OUT))
        subject_block(*self._args, self._noise.take(n), out)
        col = lambda c: np.ascontiguousarray(out[:, c : c + 3])  # noqa: E731
        return SubjectRecording(
            fs_hz=fs,
            t=np.arange(i0, i0 + n) / fs,
            emg=col(O_EMG),
            force_sensor=col(O_FSENS),
            q=col(O_Q),
            tau_muscle=col(O_TAU),
            handle_force=out[:, O_HANDLE].copy(),
            force_true=col(O_FTRUE),
            drive=col(O_DRIVE),
            activation=col(O_ACT),
            fatigue=col(O_FATIGUE),
            cycles=cycles,
            geometry=self.setup.geometry,
        )

    def _tick(self, qd) -> int:
        """Run the next sample into the output row ``_row`` (the per-sample kernel on
        preallocated buffers: the numbers of ``process_block(1, qd)``); returns its index."""
        if self.fs_hz is None:
            raise UserInputError("call start() before step() or process_block()")
        i = int(self._st[S_I])
        t_end = (i + 1) / self.fs_hz
        if t_end >= self._horizon_s:
            self._cover(t_end)
        if not self.closed_loop:
            if qd is not None:
                raise UserInputError("qd is taken in closed loop only: start(fs_hz, closed_loop=True)")
            subject_tick(*self._args, self._noise.row(), self._row)
            return i
        if qd is None:
            v = self._zero3
        elif type(qd) is np.ndarray and qd.dtype is _F64 and qd.shape == (3,):
            x, y, z = qd.tolist()
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                raise UserInputError("qd must be finite (joint velocities, rad/s)")
            v = qd
        else:
            v = _joint_velocities(qd, 1)[0]
        closed_loop_tick(*self._args, self._noise.row(), v, self._row)
        return i

    def step(self, qd: np.ndarray | None = None) -> SubjectSample | ClosedLoopSample:
        """The next sample, the numbers of a ``process_block`` of length 1; ``qd`` (3, rad/s) in
        closed loop. The sample's arrays are views of its own copy of the output row."""
        i = self._tick(qd)
        fs = self.fs_hz
        if self.closed_loop:
            return ClosedLoopSample(i / fs, self._row.copy(), self._sched, (i + 1) / fs)
        return SubjectSample(i / fs, self._row.copy())

    def step_arrays(self, qd: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Closed loop: the next sample as (emg (3,) V, tau_muscle (3,) N m, intent_direction), the
        numbers of :meth:`step`; the arrays are views of a buffer the next call overwrites, so copy
        what you keep."""
        if self.fs_hz is not None and not self.closed_loop:
            raise UserInputError("step_arrays is the closed-loop step: start(fs_hz, closed_loop=True)")
        self._tick(qd)
        return self._emg_out, self._tau_out, int(self._row[O_DIRECTION])

    def simulate(
        self,
        duration_s: float | None = None,
        n_cycles: int | None = None,
        fs_hz: float = 1000.0,
        closed_loop: bool = False,
    ) -> SubjectRecording | ClosedLoopRecording:
        """A fresh run from t = 0 lasting ``duration_s`` or exactly ``n_cycles`` pulse cycles
        (up to the end of the last cycle's period): ``start`` + one ``process_block``
        (in closed loop with the joints still, qd = 0)."""
        if (duration_s is None) == (n_cycles is None):
            raise UserInputError("give exactly one of duration_s or n_cycles")
        self.start(fs_hz, closed_loop)
        if n_cycles is not None:
            if n_cycles < 1:
                raise UserInputError(f"n_cycles must be >= 1, got {n_cycles}")
            self.schedule.cover_cycles(n_cycles)
            end_s = float(self.schedule.table[n_cycles - 1, PERIOD_END])
            return self.process_block(math.floor(end_s * fs_hz))  # stops short of the next onset
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise UserInputError(f"duration must be positive, got {duration_s} s")
        return self.process_block(int(round(duration_s * fs_hz)))
