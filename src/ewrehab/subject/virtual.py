"""The virtual subject: a seeded simulated person producing 3-channel sEMG, muscle torque,
joint angles and a 3-axis handle-force sensor reading (the embedded default data source).

Per sample (one numba kernel, :func:`subject_tick`): protocol drive -> first-order
activation dynamics (Thelen 2003 form) -> (a) sEMG = activation-modulated, band-limited
noise whose spectrum slides down with fatigue, plus crosstalk, baseline noise, mains and
motion drift; (b) force = muscle force curve of the activation delayed by the
electromechanical delay -> joint torques -> prescribed joint angles -> the sensor-frame handle
force at the current pose (:func:`handle_force_for_torques`, on ``force_torque.pose_into``) ->
the sensor reading (handle weight, bias, noise, quantisation). SI units throughout.

``simulate`` is ``start`` followed by one ``process_block`` over the whole run; ``step`` is
``process_block`` of one sample; all run the same kernel, so they agree exactly. Random
numbers come from numpy ``Generator(PCG64)`` streams spawned from the seed, drawn in the same
order whatever the block size. See ``docs/virtual_subject.md`` for the parameters and sources.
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
from ..sensing.force_torque import P_WEIGHT as FT_WEIGHT
from ..sensing.force_torque import ForceTorqueConverter, HandleGeometry, elbow_lever_m, pack_params, pose_into
from .protocol import DIRECTION, DRIVE_PEAK, HOLD_END, MUSCLE, ONSET, PERIOD_END, RELEASE_END, RISE_END
from .protocol import ConfigModel, ProtocolConfig, PulseSchedule

EMG_CHANNELS = ("biceps", "pronator_teres", "supinator")
Vec3 = tuple[float, float, float]

# --- packed parameter layout of the kernels --------------------------------------------------
P_FS, P_TAU_ACT, P_TAU_DEACT, P_TWITCH, P_COACT, P_E_HALF, P_T_REC, P_AMP_GAIN = range(8)
P_MAINS_HZ, P_MODE, P_ALPHA0, P_ALPHA1, P_BETA, P_GAMMA0, P_GAMMA_AMP, P_REF_TORQUE = range(8, 16)
P_SENSOR_SIGMA, P_SENSOR_RES = 16, 17
P_BIAS, P_WEIGHT = 18, 21  # sensor bias (3, N, sensor frame), handle weight m_h g (3, N, in {O})
N_PAR = 24
C_TMAX, C_EXPO, C_GAIN, C_BASE, C_MAINS_A, C_MAINS_PH, C_DRIFT_REST, C_DRIFT_MOT = range(8)
N_CHP = 8
S_I, S_K, S_PTR, S_Q0 = 0, 1, 2, 3  # sample index, cycle pointer, delay-line pointer, previous q (3)
N_ST = 6
M_ACT, M_EFFORT, M_TW1, M_TW2 = range(4)
# Columns of one output row.
O_EMG, O_Q, O_TAU, O_DRIVE, O_ACT, O_FATIGUE, O_FSENS, O_FTRUE = 0, 3, 6, 9, 12, 15, 18, 21
O_HANDLE = 24
N_OUT = 25
N_WHITE = 15  # per sample: fresh-spectrum (3), fatigued-spectrum (3), baseline (3), drift (3), sensor (3)
MODES = {"elbow_pulse": 0, "radioulnar_alternating": 1}


def _u(rng: np.random.Generator, lo: float, hi: float, n: int | None = None):
    """Uniform draw(s) as Python floats / tuple."""
    x = rng.uniform(lo, hi, n)
    return float(x) if n is None else tuple(float(v) for v in x)


class SubjectParams(ConfigModel):
    """Everything about the person (and their electrodes) that differs between subjects.

    Per-muscle tuples are ordered (biceps, pronator teres, supinator). Units in the names or SI.
    Defaults are mid-range values; :meth:`draw` draws a subject from a seed.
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

    @model_validator(mode="after")
    def _check_ranges(self) -> "SubjectParams":
        if min(self.max_torque_nm) <= 0:
            raise ValueError("max_torque_nm must be positive")
        if not all(0.3 <= p <= 4.0 for p in self.force_exponent):
            raise ValueError("force_exponent must lie in [0.3, 4]")
        if min(self.emg_corner_hz) * self.fatigue_corner_ratio <= self.emg_highpass_hz:
            raise ValueError("emg_corner_hz * fatigue_corner_ratio must exceed emg_highpass_hz")
        nonneg = (
            self.emg_peak_rms_v + self.baseline_noise_v + self.mains_amplitude_v
            + self.drift_rest_v + self.drift_motion_v_per_rad_s + sum(self.crosstalk, ())
        )  # fmt: skip
        if min(nonneg) < 0:
            raise ValueError("sEMG gains, noise levels and crosstalk must be non-negative")
        return self

    @classmethod
    def draw(cls, seed: int = 0, **overrides) -> "SubjectParams":
        """A subject drawn from ``seed`` (fixed draw order; ``overrides`` replace drawn fields)."""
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
        )
        drawn.update(overrides)
        return cls(**drawn)


class SetupConfig(ConfigModel):
    """The lab: handle geometry, mains frequency and the force sensor (not drawn per subject)."""

    geometry: HandleGeometry = Field(default_factory=HandleGeometry)
    mains_hz: float = Field(50.0, gt=0.0)
    sensor_noise_n: float = Field(0.05, ge=0.0)
    sensor_resolution_n: float = Field(0.02, ge=0.0)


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
def subject_tick(par, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, out):
    """One sample of the person and the force sensor; mutates the state arrays and writes the
    output row ``out`` (columns ``O_*``: sEMG V, q rad, joint torques N m, drive, activation,
    fatigue, sensor reading N, true handle force N, elbow-equivalent handle force N).
    ``w`` holds 15 standard-normal numbers for this sample."""
    fs = par[P_FS]
    dt = 1.0 / fs
    i = st[S_I]
    t = i * dt
    u_int, prim = pulse_drive(sched, st, t)
    # activation dynamics (Thelen 2003), fatigue (accumulated effort), delay line of the EMD
    L = buf.shape[1]
    ptr = int(st[S_PTR])
    rd = (ptr + 1) % L
    for j in range(3):
        u = u_int if j == prim else par[P_COACT] * u_int
        a = mus[M_ACT, j]
        if u > a:
            tau = par[P_TAU_ACT] * (0.5 + 1.5 * a)
        else:
            tau = par[P_TAU_DEACT] / (0.5 + 1.5 * a)
        a += (u - a) * (1.0 - math.exp(-dt / tau))
        mus[M_ACT, j] = a
        mus[M_EFFORT, j] += dt * (a - mus[M_EFFORT, j] / par[P_T_REC])
        buf[j, ptr] = a
        out[O_DRIVE + j] = u
        out[O_ACT + j] = a
        out[O_FATIGUE + j] = mus[M_EFFORT, j] / (mus[M_EFFORT, j] + par[P_E_HALF])
    st[S_PTR] = rd
    # muscle force curve of the delayed (optionally twitch-filtered) activation -> joint torques
    force = np.empty(3)
    for j in range(3):
        ad = buf[j, rd]
        if par[P_TWITCH] > 0.0:
            c = 1.0 - math.exp(-dt / par[P_TWITCH])
            mus[M_TW1, j] += c * (ad - mus[M_TW1, j])
            mus[M_TW2, j] += c * (mus[M_TW1, j] - mus[M_TW2, j])
            ad = mus[M_TW2, j]
        force[j] = chp[j, C_TMAX] * ad ** chp[j, C_EXPO] if ad > 0.0 else 0.0
    tau_j = np.empty(3)
    tau_j[0] = force[0]
    tau_j[1] = 0.0
    tau_j[2] = force[2] - force[1]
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
        out[O_Q + j] = q[j]
        out[O_TAU + j] = tau_j[j]
    speed = math.sqrt(speed) * fs
    # sEMG: per-muscle sources, crosstalk, baseline noise, mains, motion drift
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
    st[S_I] = i + 1.0


@njit(cache=True, nogil=True)
def subject_block(par, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w, out):
    """Run :func:`subject_tick` over ``w`` (n, 15) into ``out`` (n, 25)."""
    for i in range(w.shape[0]):
        subject_tick(par, chp, xtalk, ftp, sched, sos_fr, sos_fa, sos_dr, st, mus, buf, z_fr, z_fa, z_dr, w[i], out[i])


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


@dataclass
class SubjectSample:
    """One tick of the virtual subject (units and meaning as in :class:`SubjectRecording`)."""

    t: float
    emg: np.ndarray
    force_sensor: np.ndarray
    q: np.ndarray
    tau_muscle: np.ndarray
    handle_force: float
    force_true: np.ndarray
    drive: np.ndarray
    activation: np.ndarray
    fatigue: np.ndarray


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


# --- the subject -------------------------------------------------------------------------------


class VirtualSubject:
    """Seeded, deterministic simulated subject; streaming (``start``/``step``/``process_block``)
    and batch (``simulate``) forms run the same kernel, so they agree exactly.

    ``seed`` drives the subject draw (unless ``params`` is given), the jitter of the pulse
    schedule and all noise. The protocol's nominal peak (``peak_force_n`` at the handle in the
    elbow mode, ``peak_torque_nm`` in the radioulnar mode) is scaled by ``params.force_scale``.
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
        return p.peak_torque_nm * self.params.force_scale

    def start(self, fs_hz: float = 1000.0) -> None:
        """Reset to the beginning of the run (rested subject, t = 0) at sampling rate ``fs_hz``."""
        if not (math.isfinite(fs_hz) and fs_hz > 0):
            raise UserInputError(f"sampling rate must be positive, got {fs_hz} Hz")
        sp, su, pr = self.params, self.setup, self.protocol
        _, rng_sched, self._rng_phys, self._rng_sensor = _streams(self.seed)
        q0 = self.rest_pose()
        ref = self.reference_torque_nm()
        self.schedule = PulseSchedule(pr, rng_sched, sp.period_scale, ref, sp.max_torque_nm, sp.force_exponent)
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
        chp = np.zeros((3, N_CHP))
        chp[:, C_TMAX], chp[:, C_EXPO], chp[:, C_GAIN] = sp.max_torque_nm, sp.force_exponent, sp.emg_peak_rms_v
        chp[:, C_BASE], chp[:, C_MAINS_A] = sp.baseline_noise_v, sp.mains_amplitude_v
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
        self._par, self._chp, self._ftp = par, chp, ftp
        self._xtalk = np.ascontiguousarray(np.array(sp.crosstalk, dtype=np.float64))
        self._st = np.zeros(N_ST)
        self._st[S_Q0 : S_Q0 + 3] = q0
        self._mus = np.zeros((4, 3))
        self._buf = np.zeros((3, int(round(sp.emd_s * fs_hz)) + 1))
        self._z_fr = np.zeros((3, self._sos_fr.shape[1], 2))
        self._z_fa = np.zeros((3, self._sos_fa.shape[1], 2))
        self._z_dr = np.zeros((3, self._sos_dr.shape[0], 2))
        self.fs_hz = float(fs_hz)

    @property
    def n_samples_done(self) -> int:
        """Samples produced since ``start``."""
        return int(self._st[S_I]) if self.fs_hz is not None else 0

    def process_block(self, n: int) -> SubjectRecording:
        """The next ``n`` samples; state carries over to the next call."""
        if self.fs_hz is None:
            raise UserInputError("call start() before step() or process_block()")
        if n < 0:
            raise UserInputError(f"number of samples must be >= 0, got {n}")
        i0, fs = self.n_samples_done, self.fs_hz
        self.schedule.cover_time((i0 + n) / fs)
        w = np.empty((n, N_WHITE))
        w[:, :12] = self._rng_phys.standard_normal((n, 12))
        w[:, 12:] = self._rng_sensor.standard_normal((n, 3))
        out = np.empty((n, N_OUT))
        subject_block(
            self._par, self._chp, self._xtalk, self._ftp, np.ascontiguousarray(self.schedule.table),
            self._sos_fr, self._sos_fa, self._sos_dr, self._st, self._mus, self._buf,
            self._z_fr, self._z_fa, self._z_dr, w, out,
        )  # fmt: skip
        col = lambda c: np.ascontiguousarray(out[:, c : c + 3])  # noqa: E731
        tab = self.schedule.table
        sel = (tab[:, ONSET] >= i0 / fs) & (tab[:, ONSET] < (i0 + n) / fs)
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
            cycles=[(float(r[ONSET]), float(r[RELEASE_END]), int(r[DIRECTION])) for r in tab[sel]],
            geometry=self.setup.geometry,
        )

    def step(self) -> SubjectSample:
        """The next sample (a ``process_block`` of length 1)."""
        r = self.process_block(1)
        return SubjectSample(
            t=float(r.t[0]),
            emg=r.emg[0],
            force_sensor=r.force_sensor[0],
            q=r.q[0],
            tau_muscle=r.tau_muscle[0],
            handle_force=float(r.handle_force[0]),
            force_true=r.force_true[0],
            drive=r.drive[0],
            activation=r.activation[0],
            fatigue=r.fatigue[0],
        )

    def simulate(
        self, duration_s: float | None = None, n_cycles: int | None = None, fs_hz: float = 1000.0
    ) -> SubjectRecording:
        """A fresh run from t = 0 lasting ``duration_s`` or exactly ``n_cycles`` pulse cycles
        (up to the end of the last cycle's period): ``start`` + one ``process_block``."""
        if (duration_s is None) == (n_cycles is None):
            raise UserInputError("give exactly one of duration_s or n_cycles")
        self.start(fs_hz)
        if n_cycles is not None:
            if n_cycles < 1:
                raise UserInputError(f"n_cycles must be >= 1, got {n_cycles}")
            self.schedule.cover_cycles(n_cycles)
            end_s = float(self.schedule.table[n_cycles - 1, PERIOD_END])
            return self.process_block(math.floor(end_s * fs_hz))  # stops short of the next onset
        if not (math.isfinite(duration_s) and duration_s > 0):
            raise UserInputError(f"duration must be positive, got {duration_s} s")
        return self.process_block(int(round(duration_s * fs_hz)))
