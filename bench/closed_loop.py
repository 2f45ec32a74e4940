"""Speed of one closed-loop session on the MuJoCo plant and on its compiled twin, side by side
with the same plant and controller written for python-control and for scipy, in one run.

1. The experiments' session (the RTF targets): an elbow active-training session at 1 kHz with the
   full chain, as ``compliance.run_configuration`` builds it (``robot_chain`` with the fused input,
   K = 0.4, the biceps model calibrated on an isometric trial; the 2 N deadband;
   ``AdmittanceFilter``; DE-SMC on the nominal model; the virtual subject in closed loop) on the
   experiments' plant (``realistic_params``: encoders, drive, sensor noise and drift), timed end
   to end through ``run_session`` on ``ArmPlant`` (MuJoCo) and on ``TwinPlant``, interleaved,
   best of ``--repeats``. Both logs are compared.
2. The same plant and controller in five forms, on the same work: the ideal plant (no
   hardware, no noise) tracking a prescribed reference under the PD controller with gravity
   compensation on the nominal model (``PD.update``'s kernel ``pd_arm_tick``), with a muscle
   torque on the human arm, for ``--ode-seconds``:
   * ``ArmPlant`` + ``PD.update`` at 1 kHz (the experiments' loop without the chain);
   * ``TwinPlant`` + ``PD.update`` at 1 kHz;
   * scipy ``solve_ivp`` sampled-data: one call per 1 ms tick with the torque held (RK45), the
     same discrete controller between calls;
   * scipy ``solve_ivp`` continuous: the closed loop as one ODE (PD evaluated at every step), one call;
   * python-control: the plant and the controller as ``nlsys`` systems, ``interconnect``-ed and run
     by ``input_output_response`` (continuous time; python-control runs solve_ivp underneath).
   The ODE forms need a smooth right-hand side: there Coulomb friction is ``F_c tanh(v / 0.01 rad/s)``
   (MuJoCo and the twin use a constraint) and the joint limits are off (the reference stays inside
   them). Their right-hand side is the twin's compiled dynamics (``mass_into_ws``, ``bias_into_ws``),
   so the comparison measures the frameworks, not Python arithmetic. Every trajectory is compared
   with MuJoCo's.

Usage: ``python bench/closed_loop.py [--quick] [--seconds N] [--ode-seconds N] [--repeats N]``.
Timings only; nothing is asserted. Wall time (perf_counter) and the process's CPU time are both
printed: on a shared machine the CPU time is the steadier of the two.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import mujoco
import numba
import numpy as np
import scipy
from scipy.integrate import solve_ivp

# bench/control.py would shadow python-control (``import control``): import it without bench/ on the path
_BENCH = sys.path.pop(0)
import control as ct  # noqa: E402

sys.path.insert(0, _BENCH)

import ewrehab  # noqa: E402
from common import cpu_name, load_note  # noqa: E402
from ewrehab.control.admittance import AdmittanceFilter  # noqa: E402
from ewrehab.control.controllers import DESMC, PD, pd_arm_tick  # noqa: E402
from ewrehab.control.loop import CompliantLoop  # noqa: E402
from ewrehab.control.types import JointState, Reference  # noqa: E402
from ewrehab.experiments import compliance as comp  # noqa: E402
from ewrehab.experiments.session import run_session  # noqa: E402
from ewrehab.fusion.chain import JOINT_CHANNELS, ChainConfig, robot_chain  # noqa: E402
from ewrehab.plant import twin as tw  # noqa: E402
from ewrehab.plant.dynamics import N_DWS, PlantParams, bias_into_ws, mass_into_ws, realistic_params  # noqa: E402
from ewrehab.plant.mujoco_arm import O_Q, O_QD, O_QT, ArmPlant  # noqa: E402
from ewrehab.plant.twin import TwinPlant, make_plant  # noqa: E402

GAIN = 0.4
FRICTION_SMOOTH_RAD_S = 0.01
RTOL, ATOL = 1e-6, 1e-8
TARGETS = {"mujoco": 100.0, "twin": 1000.0}


def clocks():
    return time.perf_counter(), time.process_time()


# --- 1. the experiments' session -----------------------------------------------------------------


def session_parts(kind: str, seed: int, models: dict, pp: PlantParams):
    """Plant, loop and subject exactly as ``run_configuration`` makes them for the elbow, fused input."""
    plant = make_plant(pp, seed, kind)
    fs = 1.0 / plant.dt
    subj = comp._new_subject(seed, "elbow", 4, fs)
    chain = robot_chain(ChainConfig(min_duration_ms=20.0, gain=GAIN), pp.geometry, models.get("biceps"))
    ctl = DESMC(model=plant.nominal_model(seed=seed))
    loop = CompliantLoop(chain, AdmittanceFilter(comp.ADMITTANCE, comp.Q0), ctl, joint_channels=JOINT_CHANNELS)
    return plant, loop, comp.subject_stepper(subj)


def bench_sessions(seconds: float, repeats: int, seed: int) -> None:
    pp = realistic_params()
    ref_plant = ArmPlant(pp, seed=seed)
    models = comp.calibrate_models(seed, "elbow", ref_plant, PD(model=ref_plant.nominal_model(seed=seed)), 4,
                                   ChainConfig(min_duration_ms=20.0))
    n = int(round(seconds / pp.dt))
    tare = comp.TARE_TICKS
    sim_s = (n + tare) * pp.dt
    print(f"\n1. One closed-loop session: elbow active training, {seconds:g} s at {pp.fs_hz:g} Hz after the "
          f"{tare * pp.dt:g} s tare ({sim_s:g} simulated s), full chain (K = {GAIN}), DE-SMC, realistic plant; "
          f"best of {repeats}, plants interleaved")
    for kind in ("mujoco", "twin"):  # warm: compile and load every kernel
        plant, loop, subj = session_parts(kind, seed, models, pp)
        run_session(loop, plant, 200, comp.Q0, subject=subj, tare_ticks=comp.TARE_TICKS)
    best = {k: (np.inf, np.inf) for k in ("mujoco", "twin")}
    logs = {}
    for _ in range(repeats):
        for kind in ("mujoco", "twin"):
            plant, loop, subj = session_parts(kind, seed, models, pp)
            w0, c0 = clocks()
            logs[kind] = run_session(loop, plant, n, comp.Q0, subject=subj, tare_ticks=tare)
            w1, c1 = clocks()
            best[kind] = (min(best[kind][0], w1 - w0), min(best[kind][1], c1 - c0))
    print(f"  {'plant':28s} {'wall s':>8s} {'RTF':>7s} {'us/tick':>8s} {'CPU s':>7s} {'RTF(CPU)':>9s} {'target':>7s}")
    for kind, label in (("mujoco", "ArmPlant (MuJoCo)"), ("twin", "TwinPlant (compiled twin)")):
        w, c = best[kind]
        verdict = "met" if sim_s / w >= TARGETS[kind] else "NOT met"
        print(f"  {label:28s} {w:8.3f} {sim_s / w:7.1f} {1e6 * w / (n + tare):8.2f} {c:7.3f} {sim_s / c:9.1f} "
              f"{TARGETS[kind]:5.0f}: {verdict}")
    print(f"  twin / MuJoCo speed: {best['mujoco'][0] / best['twin'][0]:.2f}x wall, "
          f"{best['mujoco'][1] / best['twin'][1]:.2f}x CPU")
    a, b = logs["mujoco"], logs["twin"]
    print(f"  same session on both: max |q_twin - q_mujoco| {np.degrees(np.abs(a.q - b.q).max()):.3f} deg "
          f"(elbow range {np.degrees(np.ptp(a.q[:, 0])):.1f} deg), max |fused| difference "
          f"{np.abs(a.fused_n - b.fused_n).max():.3f} N; intent equal on "
          f"{100 * np.mean(a.intent_dir == b.intent_dir):.2f}% of ticks")


# --- 2. the same plant and controller in five forms -------------------------------------------


@numba.njit(cache=False)
def plant_rhs(tp, x, u, tmus, vs, xd, ws, dws):
    """d/dt [q_robot, q_human, qd_robot, qd_human] (12,) of the twin's plant under motor torque u
    and muscle torques tmus (3, N*m each), Coulomb friction smoothed as F_c tanh(v / vs), no limits."""
    par_r, par_h = tp[tw.T_DR:tw.T_DR + tw.N_DYN], tp[tw.T_DH:tw.T_DH + tw.N_DYN]
    qr, qh, vr, vh = x[0:3], x[3:6], x[6:9], x[9:12]
    Mr, Mh, Minv = ws[0:3, 0:3], ws[3:6, 0:3], ws[9:12, 0:3]
    f, bias = ws[18], ws[20]
    mass_into_ws(par_r, qr, Mr, dws)
    bias_into_ws(par_r, qr, vr, bias[0:3], dws)
    mass_into_ws(par_h, qh, Mh, dws)
    bias_into_ws(par_h, qh, vh, bias[3:6], dws)
    for j in range(3):
        fc = -tp[tw.T_KC + j] * (qh[j] - qr[j]) - tp[tw.T_BC + j] * (vh[j] - vr[j])
        f[j] = (u[j] - fc - tp[tw.T_BR + j] * vr[j] - tp[tw.T_FRIC + j] * np.tanh(vr[j] / vs) - bias[j])
        f[3 + j] = tmus[j] + fc - tp[tw.T_BH + j] * vh[j] - tp[tw.T_KH + j] * (qh[j] - tp[tw.T_REST + j]) - bias[3 + j]
    for j in range(6):
        xd[j] = x[6 + j]
    tw._inv3(Mr, Minv)
    for a in range(3):
        xd[6 + a] = Minv[a, 0] * f[0] + Minv[a, 1] * f[1] + Minv[a, 2] * f[2]
    tw._inv3(Mh, Minv)
    for a in range(3):
        xd[9 + a] = Minv[a, 0] * f[3] + Minv[a, 1] * f[4] + Minv[a, 2] * f[5]


class Work:
    """The tracking task: reference, muscle torque and the PD controller, continuous and sampled."""

    def __init__(self, seconds: float, seed: int) -> None:
        self.pp = PlantParams()
        self.dt = self.pp.dt
        self.n = int(round(seconds / self.dt))
        self.t = np.arange(self.n) * self.dt
        self.center = np.radians([-60.0, 0.0, 0.0])
        self.amp = np.radians([20.0, 12.0, 30.0])
        self.w = 2 * np.pi * np.array([0.25, 0.4, 0.3])
        self.mus_amp = np.array([1.5, 0.2, 0.1])
        self.mus_w = 2 * np.pi * np.array([0.4, 0.5, 0.35])
        self.q_ref = self.center + self.amp * np.sin(np.outer(self.t, self.w))
        self.qd_ref = self.amp * self.w * np.cos(np.outer(self.t, self.w))
        self.tmus = self.mus_amp * np.sin(np.outer(self.t, self.mus_w))
        self.q0 = self.q_ref[0].copy()
        self.ctl = PD(model=ArmPlant(self.pp).nominal_model(seed=seed))
        self.tp = tw.pack_twin(self.pp)
        self.ws = np.zeros((tw.N_TWS, 6))
        self.dws = np.zeros((N_DWS, 3, 3))
        self.cws = np.empty_like(self.ctl._ws)
        self.x0 = np.concatenate([self.q0, self.q0, np.zeros(6)])
        self._xd = np.zeros(12)
        self._u = np.zeros(3)

    def ref_at(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        return self.center + self.amp * np.sin(self.w * t), self.amp * self.w * np.cos(self.w * t)

    def pd(self, q, qd, q_d, qd_d) -> np.ndarray:
        """PD.update's kernel (Kp e + Kd de + G_nominal(q))."""
        u = np.empty(3)
        pd_arm_tick(self.ctl.model._par, self.cws, self.ctl._kp, self.ctl._kd, q, qd, q_d, qd_d, u)
        return u

    def rhs(self, x: np.ndarray, u: np.ndarray, tmus: np.ndarray) -> np.ndarray:
        xd = np.empty(12)
        plant_rhs(self.tp, x, u, tmus, FRICTION_SMOOTH_RAD_S, xd, self.ws, self.dws)
        return xd

    # the variants: each returns the robot's q (n, 3) at the tick instants

    def loop(self, plant) -> np.ndarray:
        plant.reset(self.q0)
        out = plant._out  # the output buffer step_fast returns, holding the observation at t = 0
        q, qd = out[O_Q], out[O_QD]
        Q = np.empty((self.n, 3))
        ctl, dt, zero = self.ctl, self.dt, np.zeros(3)
        for i in range(self.n):
            Q[i] = out[O_QT]
            u = ctl.update(JointState(q, qd), Reference(self.q_ref[i], self.qd_ref[i], zero), dt)
            plant.step_fast(u, self.tmus[i])
        return Q

    def ivp_sampled(self) -> np.ndarray:
        x = self.x0.copy()
        Q = np.empty((self.n, 3))
        for i in range(self.n):
            Q[i] = x[:3]
            u = self.pd(x[:3], x[6:9], self.q_ref[i], self.qd_ref[i])
            tm = self.tmus[i]
            sol = solve_ivp(lambda t, y: self.rhs(y, u, tm), (0.0, self.dt), x, method="RK45", rtol=RTOL, atol=ATOL)
            x = sol.y[:, -1]
        return Q

    def closed_rhs(self, t: float, x: np.ndarray) -> np.ndarray:
        q_d, qd_d = self.ref_at(t)
        return self.rhs(x, self.pd(x[:3], x[6:9], q_d, qd_d), self.mus_amp * np.sin(self.mus_w * t))

    def ivp_continuous(self) -> tuple[np.ndarray, int]:
        sol = solve_ivp(self.closed_rhs, (0.0, self.t[-1]), self.x0, method="RK45", t_eval=self.t, rtol=RTOL,
                        atol=ATOL)
        return sol.y[:3].T, sol.nfev

    def control_system(self):
        names = [f"{s}{j}" for s in ("q", "v") for j in range(3)]
        plant = ct.nlsys(lambda t, x, u, params: self.rhs(x, u[:3], u[3:6]),
                         lambda t, x, u, params: np.concatenate([x[0:3], x[6:9]]),
                         inputs=[f"u{j}" for j in range(3)] + [f"m{j}" for j in range(3)], outputs=names,
                         states=12, name="plant")
        ctrl = ct.nlsys(None, lambda t, x, u, params: self.pd(u[0:3], u[3:6], u[6:9], u[9:12]),
                        inputs=names + [f"r{j}" for j in range(3)] + [f"rd{j}" for j in range(3)],
                        outputs=[f"u{j}" for j in range(3)], name="ctrl")
        return ct.interconnect([plant, ctrl], inplist=[f"r{j}" for j in range(3)] + [f"rd{j}" for j in range(3)]
                               + [f"m{j}" for j in range(3)], outlist=[f"q{j}" for j in range(3)],
                               inputs=[f"r{j}" for j in range(3)] + [f"rd{j}" for j in range(3)]
                               + [f"m{j}" for j in range(3)], outputs=[f"q{j}" for j in range(3)])

    def python_control(self, sys_) -> np.ndarray:
        U = np.vstack([self.q_ref.T, self.qd_ref.T, self.tmus.T])
        r = ct.input_output_response(sys_, self.t, U, self.x0, solve_ivp_method="RK45",
                                     solve_ivp_kwargs={"rtol": RTOL, "atol": ATOL})
        return np.asarray(r.outputs).T


def bench_frameworks(seconds: float, repeats: int, seed: int) -> None:
    w = Work(seconds, seed)
    sim_s = w.n * w.dt
    print(f"\n2. The same plant and controller in five forms: {sim_s:g} simulated s of PD tracking at "
          f"{w.pp.fs_hz:g} Hz (ideal plant), muscle torque on the arm; solve_ivp RK45 rtol {RTOL:g} atol {ATOL:g}; "
          f"best of {repeats} (the slow ODE variants: of 1)")
    short = Work(0.05, seed)  # warm every path (numba compiles, python-control builds)
    short.loop(ArmPlant(short.pp))
    short.loop(TwinPlant(short.pp))
    short.ivp_sampled()
    short.ivp_continuous()
    short.python_control(short.control_system())
    sys_ = w.control_system()
    mj, twin = ArmPlant(w.pp), TwinPlant(w.pp)
    variants = [
        ("ArmPlant (MuJoCo) + PD.update, 1 kHz", lambda: w.loop(mj), repeats),
        ("TwinPlant + PD.update, 1 kHz", lambda: w.loop(twin), repeats),
        ("scipy solve_ivp per 1 ms tick, torque held", w.ivp_sampled, 1),
        ("scipy solve_ivp, continuous closed loop", lambda: w.ivp_continuous()[0], 1),
        ("python-control nlsys + interconnect + input_output_response", lambda: w.python_control(sys_), 1),
    ]
    res = {}
    for name, fn, reps in variants:
        best_w = best_c = np.inf
        for _ in range(reps):
            w0, c0 = clocks()
            Q = fn()
            w1, c1 = clocks()
            best_w, best_c = min(best_w, w1 - w0), min(best_c, c1 - c0)
        res[name] = (best_w, best_c, Q)
    ref_w, ref_c, ref_q = res[variants[0][0]]
    print(f"  {'variant':60s} {'wall s':>8s} {'RTF':>8s} {'CPU s':>7s} {'x MuJoCo':>8s} {'max |q - q_MuJoCo|':>19s}")
    for name, (bw, bc, Q) in res.items():
        err = np.degrees(np.abs(Q - ref_q).max())
        print(f"  {name:60s} {bw:8.3f} {sim_s / bw:8.1f} {bc:7.3f} {ref_w / bw:8.3f} {err:15.3f} deg")
    print(f"  (the elbow swings {np.degrees(np.ptp(ref_q[:, 0])):.1f} deg; the continuous forms differ from the"
          f" sampled ones by the zero-order hold of the 1 kHz controller and by the smoothed friction)")
    _, nfev = w.ivp_continuous()
    print(f"  solve_ivp continuous: {nfev} right-hand-side evaluations ({nfev / w.n:.1f} per control period)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="10 s session, 2 s of ODE work, 2 repeats")
    ap.add_argument("--seconds", type=float, default=None, help="session length after the tare (default 60)")
    ap.add_argument("--ode-seconds", type=float, default=None, help="simulated s of part 2 (default 10)")
    ap.add_argument("--repeats", type=int, default=None, help="best of (default 3)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    seconds = args.seconds if args.seconds is not None else (10.0 if args.quick else 60.0)
    ode_s = args.ode_seconds if args.ode_seconds is not None else (2.0 if args.quick else 10.0)
    repeats = args.repeats if args.repeats is not None else (2 if args.quick else 3)
    if seconds < 1.0 or ode_s < 0.1 or repeats < 1:
        ap.error("--seconds >= 1, --ode-seconds >= 0.1 and --repeats >= 1")
    t_start = time.perf_counter()
    print("ewrehab closed-loop benchmark")
    print(f"  python {platform.python_version()}  numpy {np.__version__}  scipy {scipy.__version__}  "
          f"numba {numba.__version__}  mujoco {mujoco.__version__}  python-control {ct.__version__}  "
          f"ewrehab {ewrehab.__version__}")
    print(f"  CPU: {cpu_name()} ({os.cpu_count()} logical CPUs, {platform.machine()}, {platform.system()}); "
          f"{load_note()} at start")
    bench_sessions(seconds, repeats, args.seed)
    bench_frameworks(ode_s, repeats, args.seed)
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s; {load_note()} at end (this run adds ~1; more means "
          f"other processes shared the 2 CPUs and inflated the wall times)")


if __name__ == "__main__":
    sys.exit(main())
