"""Speed of the sensing chain, side by side with baselines measured in the same run.

1-2. Per-tick latency of the composed intention chain (3 sEMG channels: force->torque, band-pass
   + notch, sliding RMS, quadratic force model, Kalman fusion, intention, active segments) on
   virtual-subject data, one tick per call: ``IntentionChain.step``, the raw njit ``chain_tick``
   on preallocated arrays (what a real-time loop would call), and the same chain written tick
   by tick with scipy ``sosfilt``(zi), a numpy ring-buffer RMS, ``np.polyval``, filterpy's
   ``KalmanFilter`` and a numpy force->torque map. Median / p99 in microseconds.
3. Batch throughput of the sEMG filter (ours vs ``scipy.signal.sosfilt``), of the whole chain's
   ``process_block``, and of NeuroKit2's ``emg_process`` on one channel as a reference point.

Usage: ``python bench/sensing.py [--ticks N] [--quick]``. Timings only; nothing is asserted.
"""

from __future__ import annotations

import argparse
import gc
import math
import os
import platform
import sys
import time
import warnings

import numpy as np
import numba
import scipy
import scipy.signal

from common import best_of, cpu_name, load_note
from ewrehab.fusion import chain as chain_mod
from ewrehab.fusion.chain import ChainConfig, FusedChannel, IntentionChain
from ewrehab.sensing.emg_filter import design_emg_sos, filter_emg
from ewrehab.sensing.emg_force import QuadraticForceModel
from ewrehab.sensing.envelope import ms_to_samples, sliding_rms
from ewrehab.sensing.force_torque import HandleGeometry, torque_matrix
from ewrehab.subject.virtual import VirtualSubject

TARGETS_US = (10.0, 2.0)  # the sensing issue's target, then the performance issue's (3 channels)
FS_HZ = 1000.0


@numba.njit(cache=True)
def _tick_loop(fb, ib, lay, emg, f_sensor, q):
    """``chain_tick`` once per sample from compiled code: the streaming kernel without Python dispatch
    (it rebuilds the chain's array views from the packed buffers on every call)."""
    flags = 0
    for i in range(emg.shape[0]):
        flags |= chain_mod.chain_tick(fb, ib, lay, emg[i], f_sensor[i], q[i], True)
    return flags


# --- setup -----------------------------------------------------------------------------------



def fit_model(rec, cfg: ChainConfig) -> QuadraticForceModel:
    """The biceps RMS -> elbow force model, fitted on the whole run (speed does not depend on it)."""
    measured = rec.measured_elbow_force()
    filt = filter_emg(rec.emg, rec.fs_hz, low_hz=cfg.band_low_hz, high_hz=cfg.band_high_hz,
                      order=cfg.filter_order, notch_hz=cfg.notch_hz)
    rms = sliding_rms(filt, rec.fs_hz, cfg.rms_window_ms)
    return QuadraticForceModel("biceps", direction=1).fit(rms[:, 0], measured)


def rest_mask(rec) -> np.ndarray:
    return rec.t < rec.cycles[0][0] - 0.05


def new_chain(rec, cfg: ChainConfig, model: QuadraticForceModel, segments: bool = True) -> IntentionChain:
    """A fresh elbow chain (biceps model), tared on the lead-in rest; active segments fitted if asked."""
    rest = rest_mask(rec)
    chain = IntentionChain(cfg, [FusedChannel("elbow", [(0, model)])], n_emg=rec.emg.shape[1], geometry=rec.geometry)
    return chain.fit_rest(rec.emg[rest] if segments else None, rec.force_sensor[rest], rec.q[rest])


# --- the tick-by-tick baseline ---------------------------------------------------------------


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b for 3-vectors (np.cross costs ~10-20 us per call on small arrays)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def pose_np(q: np.ndarray, geom: HandleGeometry) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Numpy form of Eqs 1-10: torque matrix T (3, 3), sensor rotation R_S, O->P' (3,), q in rad."""
    ca, sa = math.cos(q[0]), math.sin(q[0])
    cb, sb = math.cos(q[1]), math.sin(q[1])
    cp, sp = math.cos(q[2] + geom.theta_rad), math.sin(q[2] + geom.theta_rad)
    rx = np.array([[1.0, 0.0, 0.0], [0.0, ca, -sa], [0.0, sa, ca]])
    ry = np.array([[cb, 0.0, sb], [0.0, 1.0, 0.0], [-sb, 0.0, cb]])
    rz = np.array([[cp, -sp, 0.0], [sp, cp, 0.0], [0.0, 0.0, 1.0]])
    rp = rx @ ry
    rs = rp @ rz
    d = rs @ np.array([0.0, geom.n_m, geom.m_m])
    opp = np.array([0.0, -geom.h_m * sa, geom.h_m * ca]) + d
    # rows: elbow (X of {O} through O), wrist (Y of {P} through P), radioulnar (Z of {P} through P)
    c = np.vstack([cross(np.array([1.0, 0.0, 0.0]), opp), cross(rp[:, 1], d), cross(rp[:, 2], d)])
    return c @ rs, rs, opp


class NaiveChain:
    """The chain as a careful user would write it with scipy/numpy/filterpy, one tick per call.

    ``one_call`` filters the 3 channels with one ``sosfilt`` call (zi (sections, 3, 2)) instead
    of one call per channel.
    """

    def __init__(self, cfg: ChainConfig, model: QuadraticForceModel, geom: HandleGeometry, kalman,
                 f_rest: np.ndarray, q_rest: np.ndarray, n_emg: int = 3, one_call: bool = False) -> None:
        from filterpy.kalman import KalmanFilter

        self.sos = design_emg_sos(cfg.fs_hz, cfg.band_low_hz, cfg.band_high_hz, cfg.filter_order, cfg.notch_hz)
        self.n_emg = n_emg
        self.one_call = one_call
        self.zi3 = np.zeros((self.sos.shape[0], n_emg, 2))
        self.zi = [np.zeros((self.sos.shape[0], 2)) for _ in range(n_emg)]
        self.n = ms_to_samples(cfg.rms_window_ms, cfg.fs_hz, "rms_window_ms")
        self.buf = np.zeros((n_emg, self.n))
        self.sum = np.zeros(n_emg)
        self.pos = 0
        self.filled = 0
        self.poly = model.coef_[::-1].copy()  # np.polyval wants the highest power first
        self.floor = model.floor_n
        self.geom = geom
        self.weight = geom.handle_mass_kg * np.asarray(geom.gravity_o)
        self.bias = np.mean([f - pose_np(q, geom)[1].T @ self.weight for f, q in zip(f_rest, q_rest)], axis=0)
        kf = KalmanFilter(dim_x=1, dim_z=1, dim_u=1)
        kf.F[:] = 1.0
        kf.B = np.array([[1.0]])
        kf.H[:] = 1.0
        kf.Q[:] = kalman.q
        kf.R[:] = kalman.r
        kf.x[:] = 0.0
        kf.P[:] = kalman.state[0, 1]  # the chain starts at the Riccati steady state
        self.kf = kf
        self.f_prev = 0.0
        self.threshold = cfg.threshold_n
        self.active = False

    def tick(self, emg: np.ndarray, f_sensor: np.ndarray, q: np.ndarray):
        """One sample: sEMG (3,) V, sensor force (3,) N, q (3,) rad -> (filtered, rms, f_meas, fused, intent)."""
        if self.one_call:
            y2, self.zi3 = scipy.signal.sosfilt(self.sos, emg.reshape(-1, 1), axis=-1, zi=self.zi3)
            y = y2[:, 0]
        else:
            y = np.empty(self.n_emg)
            for c, zi in enumerate(self.zi):
                yc, self.zi[c] = scipy.signal.sosfilt(self.sos, emg[c:c + 1], zi=zi)
                y[c] = yc[0]
        sq = y * y
        self.sum += sq - self.buf[:, self.pos]
        self.buf[:, self.pos] = sq
        self.pos = (self.pos + 1) % self.n
        self.filled = min(self.filled + 1, self.n)
        rms = np.sqrt(np.maximum(self.sum, 0.0) / max(self.filled - 1, 1))
        f_emg = max(np.polyval(self.poly, rms[0]), self.floor)
        T, rs, opp = pose_np(q, self.geom)
        tau = T @ (f_sensor - self.bias - rs.T @ self.weight)
        f_meas = tau[0] / math.hypot(opp[1], opp[2])
        self.kf.predict(u=np.array([[f_emg - self.f_prev]]))
        self.kf.update(np.array([[f_meas]]))
        self.f_prev = f_emg
        fused = self.kf.x[0, 0]
        self.active = fused > self.threshold if not self.active else not fused < self.threshold
        return y, rms, f_meas, fused, int(self.active)


# --- timing helpers ---------------------------------------------------------------------------


class Variant:
    """One per-tick implementation: ``call(emg, f_sensor, q)`` with its own state; ``record(j, result)``
    keeps outputs for the same-work check (outside the timed region)."""

    def __init__(self, name: str, call, record=None, target: bool = False) -> None:
        self.name, self.call, self.record, self.target = name, call, record, target
        self.ns: np.ndarray | None = None


def time_interleaved(variants: list[Variant], rec, warm: int, n: int, chunk: int = 500) -> None:
    """Warm each variant on samples [0, warm), then time one call per sample on [warm, warm + n)
    with time.perf_counter_ns, the variants taking turns in chunks so that changing machine load
    hits them alike. Each variant sees every sample in order."""
    emg, fsen, q = rec.emg, rec.force_sensor, rec.q
    for v in variants:
        for i in range(warm):
            v.call(emg[i], fsen[i], q[i])
        v.ns = np.empty(n, dtype=np.int64)
    clock = time.perf_counter_ns
    gc.collect()
    for c0 in range(0, n, chunk):
        for v in variants:
            call, ns, record = v.call, v.ns, v.record
            for j in range(c0, min(c0 + chunk, n)):
                i = warm + j
                e, f, qq = emg[i], fsen[i], q[i]
                t0 = clock()
                r = call(e, f, qq)
                ns[j] = clock() - t0
                if record is not None:
                    record(j, r)



def raw_tick_call(chain: IntentionChain, entry_point: bool = False):
    """``call(emg, f_sensor, q)`` running the njit ``chain_tick`` on the chain's packed buffers
    (``IntentionChain.packed``: parameters, state, output vector), as a real-time loop would;
    with ``entry_point`` the compiled overload is called directly, skipping numba's per-call
    argument-type dispatch."""
    fb, ib, lay = chain.packed
    out = chain._tick_out  # the output vector chain_tick writes (a view of fb)
    fn = chain_mod.chain_tick
    if entry_point:
        z3 = np.zeros(3)
        probe = (fb, ib, lay, z3, z3, z3, True)
        fn(*probe)  # make sure the overload exists
        chain.reset()
        fb, ib, lay = chain.packed
        out = chain._tick_out
        fn = fn.overloads[tuple(fn.typeof_pyval(a) for a in probe)].entry_point

    def call(e, f, q):
        fn(fb, ib, lay, e, f, q, True)
        return out

    return call


class Recorder:
    """Collects per-tick (filtered (k), rms (k), f_meas, fused, intent) rows."""

    def __init__(self, n: int, k: int) -> None:
        self.k = k
        self.rows = np.empty((n, 2 * k + 3))

    def step(self, j: int, r) -> None:
        """``r`` is IntentionChain.step's output vector: [filtered, rms, active (k), f_emg, f_meas, fused, intent]."""
        k = self.k
        self.rows[j, :k] = r[:k]
        self.rows[j, k:2 * k] = r[k:2 * k]
        self.rows[j, 2 * k:] = r[3 * k + 1], r[3 * k + 2], r[3 * k + 3]

    def naive(self, j: int, r) -> None:
        y, rms, fm, fu, it = r
        k = self.k
        self.rows[j, :k] = y
        self.rows[j, k:2 * k] = rms
        self.rows[j, 2 * k:] = fm, fu, it


def same_work(a: Recorder, b: Recorder) -> str:
    k = a.k
    d = np.abs(a.rows - b.rows)
    return (f"max |d filtered| {d[:, :k].max():.1e} V, |d rms| {d[:, k:2 * k].max():.1e} V, "
            f"|d f_meas| {d[:, 2 * k].max():.1e} N, |d fused| {d[:, 2 * k + 1].max():.1e} N, "
            f"intent equal on {np.mean(d[:, -1] == 0) * 100:.2f}% of ticks")



# --- main -----------------------------------------------------------------------------------


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ticks", type=int, default=None,
                    help="timed ticks per variant (default 20000, 5000 with --quick)")
    ap.add_argument("--quick", action="store_true", help="fewer ticks and repeats, 20 s batch")
    args = ap.parse_args(argv)
    n_ticks = args.ticks if args.ticks is not None else (5000 if args.quick else 20000)
    if n_ticks < 100:
        ap.error("--ticks must be at least 100")
    warm = 2000
    batch_s = 20.0 if args.quick else 60.0
    repeats = 3 if args.quick else 7
    t_start = time.perf_counter()

    print("ewrehab sensing benchmark")
    print(f"  python {platform.python_version()}  numpy {np.__version__}  scipy {scipy.__version__}  "
          f"numba {numba.__version__}")
    print(f"  CPU: {cpu_name()} ({os.cpu_count()} logical CPUs, {platform.machine()}, {platform.system()}); "
          f"{load_note()} at start")

    cfg = ChainConfig(envelope="rms")  # the hand-written baselines compute the Eq 16 RMS
    duration = max(batch_s, (warm + n_ticks) / FS_HZ + 1.0) + 3.0
    t0 = time.perf_counter()
    rec = VirtualSubject(seed=0).simulate(duration_s=duration, fs_hz=FS_HZ)
    model = fit_model(rec, cfg)
    rest = rest_mask(rec)
    k = rec.emg.shape[1]
    sos = design_emg_sos(cfg.fs_hz, cfg.band_low_hz, cfg.band_high_hz, cfg.filter_order, cfg.notch_hz)
    print(f"  data: virtual subject seed 0, {len(rec.t)} samples x {k} sEMG channels at {FS_HZ:g} Hz "
          f"({duration:.0f} s, {len(rec.cycles)} pulses); chain: 1 fused elbow channel from the sensor "
          f"vector and q, biceps force model, {sos.shape[0]} biquads per channel, {cfg.rms_window_ms:g} ms RMS; "
          f"setup {time.perf_counter() - t0:.1f} s")

    # ---- 1+2: per-tick latency ----------------------------------------------------------------
    seg, noseg = new_chain(rec, cfg, model, True), new_chain(rec, cfg, model, False)
    rec_step, rec_b1, rec_b2 = Recorder(n_ticks, k), Recorder(n_ticks, k), Recorder(n_ticks, k)
    b1 = NaiveChain(cfg, model, rec.geometry, noseg.kalmans[0], rec.force_sensor[rest], rec.q[rest], k)
    b2 = NaiveChain(cfg, model, rec.geometry, noseg.kalmans[0], rec.force_sensor[rest], rec.q[rest], k, one_call=True)
    variants = [
        Variant("timer + empty call (floor)", lambda e, f, q: None),
        Variant("IntentionChain.step, with active segments", lambda e, f, q: seg.step(e, f_sensor=f, q=q),
                target=True),
        Variant("IntentionChain.step, no active segments", lambda e, f, q: noseg.step(e, f_sensor=f, q=q),
                rec_step.step, target=True),
        Variant("chain_tick raw, preallocated, with segments", raw_tick_call(new_chain(rec, cfg, model, True)),
                target=True),
        Variant("chain_tick raw, preallocated, no segments", raw_tick_call(new_chain(rec, cfg, model, False)),
                target=True),
    ]
    try:
        variants.append(Variant("chain_tick compiled entry point (no type dispatch), segs",
                                raw_tick_call(new_chain(rec, cfg, model, True), entry_point=True), target=True))
    except (KeyError, AttributeError) as exc:  # numba internals moved
        print(f"  (entry-point variant skipped: {exc!r})")
    variants += [
        Variant("B1: sosfilt(zi) per channel + numpy + polyval + filterpy", b1.tick, rec_b1.naive),
        Variant("B2: as B1, one sosfilt call for the 3 channels", b2.tick, rec_b2.naive),
    ]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        time_interleaved(variants, rec, warm, n_ticks)

    # the whole chain inside numba: process_block over the run, cost per tick
    kern = new_chain(rec, cfg, model, True)
    kern.process_block(rec.emg[:warm], f_sensor=rec.force_sensor[:warm], q=rec.q[:warm])

    def block_all():
        kern.reset()
        kern.process_block(rec.emg, f_sensor=rec.force_sensor, q=rec.q)

    kernel_us = best_of(block_all, repeats) / len(rec.t) * 1e6
    ticker = new_chain(rec, cfg, model, True)
    emg_c, fs_c, q_c = (np.ascontiguousarray(a) for a in (rec.emg, rec.force_sensor, rec.q))
    _tick_loop(*ticker.packed, emg_c[:warm], fs_c[:warm], q_c[:warm])

    def ticks_all():
        ticker.reset()
        _tick_loop(*ticker.packed, emg_c, fs_c, q_c)

    tick_loop_us = best_of(ticks_all, repeats) / len(rec.t) * 1e6

    med = {v.name: float(np.median(v.ns)) / 1e3 for v in variants}
    base1, base2 = med[variants[-2].name], med[variants[-1].name]
    print(f"\n1-2. Per-tick latency, one tick per Python call: {n_ticks} timed ticks per variant after "
          f"{warm} warm-up, time.perf_counter_ns around each call, variants interleaved in chunks of 500")
    hdr = f"  {'variant':58s} {'median us':>9s} {'p99 us':>8s} {'max us':>8s} {'B1/x':>7s} {'B2/x':>7s}"
    print(hdr)
    print("  " + "-" * (len(hdr) - 2))
    for v in variants:
        m, p99, mx = med[v.name], np.percentile(v.ns, 99) / 1e3, v.ns.max() / 1e3
        ratios = f"{base1 / m:6.1f}x {base2 / m:6.1f}x" if v is not variants[0] else f"{'-':>7s} {'-':>7s}"
        print(f"  {v.name:58s} {m:9.2f} {p99:8.2f} {mx:8.1f} {ratios}")
    print(f"  {'kernel only: process_block(whole run) / ticks (mean)':58s} {kernel_us:9.2f} {'':8s} {'':8s} "
          f"{base1 / kernel_us:6.0f}x {base2 / kernel_us:6.0f}x")
    print(f"  {'kernel only: chain_tick per sample from compiled code (mean)':58s} {tick_loop_us:9.2f} {'':8s} {'':8s} "
          f"{base1 / tick_loop_us:6.0f}x {base2 / tick_loop_us:6.0f}x")
    print(f"  same work, step (no segments) vs B1: {same_work(rec_step, rec_b1)}")
    print(f"  same work, step (no segments) vs B2: {same_work(rec_step, rec_b2)}")
    q0 = rec.q[warm]
    print(f"  numpy pose vs ewrehab torque_matrix: max |dT| "
          f"{np.abs(pose_np(q0, rec.geometry)[0] - torque_matrix(q0, rec.geometry)).max():.1e} N m/N")
    for target in TARGETS_US:
        print(f"  target <= {target:g} us per tick on this machine:")
        for v in variants:
            if v.target:
                p99 = np.percentile(v.ns, 99) / 1e3
                verdict = ("met (median and p99)" if p99 <= target else
                           "met at the median, not at p99" if med[v.name] <= target else "NOT met")
                print(f"    {v.name:58s} {verdict}")

    # ---- 3: batch throughput --------------------------------------------------------------------
    nb = int(batch_s * FS_HZ)
    x = np.ascontiguousarray(rec.emg[:nb])
    fsen, qq = np.ascontiguousarray(rec.force_sensor[:nb]), np.ascontiguousarray(rec.q[:nb])
    kw = dict(low_hz=cfg.band_low_hz, high_hz=cfg.band_high_hz, order=cfg.filter_order, notch_hz=cfg.notch_hz)
    y_ours = filter_emg(x, FS_HZ, **kw)
    y_scipy = scipy.signal.sosfilt(sos, x, axis=0)
    err = np.abs(y_ours - y_scipy).max() / np.abs(y_scipy).max()

    bench_rows = [
        ("ewrehab filter_emg (numba sos_tick loop)", best_of(lambda: filter_emg(x, FS_HZ, **kw), repeats), k),
        ("scipy.signal.sosfilt(sos, x, axis=0)", best_of(lambda: scipy.signal.sosfilt(sos, x, axis=0), repeats), k),
    ]

    def chain_all():
        kern.reset()
        kern.process_block(x, f_sensor=fsen, q=qq)

    bench_rows.append(("ewrehab IntentionChain.process_block (whole chain)", best_of(chain_all, repeats), k))
    try:
        import neurokit2 as nk

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            nk.emg_process(x[:2000, 0], sampling_rate=int(FS_HZ))
            t = best_of(lambda: nk.emg_process(x[:, 0], sampling_rate=int(FS_HZ)), 1 if args.quick else 3)
        bench_rows.append((f"neurokit2 {nk.__version__} emg_process, one channel", t, 1))
    except ImportError:
        print("  (neurokit2 not installed: skipped)")

    print(f"\n3. Batch throughput on {batch_s:g} s at {FS_HZ:g} Hz, best of {repeats} (neurokit2: of "
          f"{1 if args.quick else 3}); samples/s/ch = samples per second per channel (= ticks/s), "
          f"samples/s = over all channels")
    hdr = f"  {'implementation':52s} {'ch':>3s} {'time ms':>9s} {'samples/s/ch':>12s} {'samples/s':>10s} {'x realtime':>10s}"
    print(hdr)
    print("  " + "-" * (len(hdr) - 2))
    for name, t, nch in bench_rows:
        print(f"  {name:52s} {nch:3d} {t * 1e3:9.2f} {nb / t:12.3g} {nb * nch / t:10.3g} {batch_s / t:9.0f}x")
    print(f"  filter_emg vs sosfilt: same sos, max relative difference {err:.1e}")
    print("  emg_process does other work: zero-phase (non-causal) filtfilt 4th-order 100 Hz high-pass,\n"
          "  detrend, TKEO, linear envelope, threshold activation, a pandas DataFrame. The chain row adds\n"
          "  force->torque, RMS, force model, Kalman, intention and active segments to the filter.")
    print(f"\ntotal {time.perf_counter() - t_start:.1f} s; {load_note()} at end (this run adds ~1; more "
          f"means other processes shared the {os.cpu_count()} CPUs and inflated the timings)")


if __name__ == "__main__":
    sys.exit(main())
