"""Study scaling: the same fusion study of 1, 2, 4, ... subjects on the local engine (processes)
and on dask (a LocalCluster on 127.0.0.1), side by side in one run; memory per subject and for
the whole study; optionally the 1000-subject study on the local engine (``--thousand``).

Both engines are started once and warmed up (every worker has imported the package and loaded
its numba kernels) before the timed studies, whose wall time therefore measures the subjects
and the engine's scheduling, not start-up; the start-up is printed separately. Each size runs
on both engines in turn, in alternating order, ``--repeats`` times, and each engine's best is
kept, so that the load of a shared machine weighs on both alike. The memory of a study is the
peak of the summed resident set of this process and the engine's workers, sampled every 50 ms; the memory of one subject is a fresh process's peak RSS running one subject minus
its RSS once the package is imported and warmed up on another subject.

    python bench/study_scaling.py [--max 32] [--workers 2] [--thousand] [--quick]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import resource
import tempfile
import threading
import time

import psutil

from common import cpu_name, load_note
from ewrehab.experiments.engine import DaskEngine, LocalEngine
from ewrehab.experiments.study import Study, StudyConfig, _subject_task
from ewrehab.subject.population import population


class PeakRSS:
    """Peak summed RSS (bytes) of this process and the processes ``pids()`` names while the block
    runs, sampled every 50 ms."""

    def __init__(self, pids=lambda: ()) -> None:
        self.pids = pids

    def __enter__(self) -> "PeakRSS":
        self.peak, self._stop = 0, threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            total = 0
            for pid in {os.getpid(), *self.pids()}:
                try:
                    total += psutil.Process(pid).memory_info().rss
                except psutil.Error:
                    pass
            self.peak = max(self.peak, total)
            time.sleep(0.05)

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._t.join()


def cpu_seconds(pids: list[int]) -> float:
    """User + system CPU time (s) of the processes ``pids`` so far."""
    total = 0.0
    for pid in pids:
        t = psutil.Process(pid).cpu_times()
        total += t.user + t.system
    return total


def worker_pids(eng) -> list[int]:
    """The engine's worker processes."""
    if isinstance(eng, DaskEngine):
        return list(eng.client.run(os.getpid).values())
    return [p.pid for p in (eng._pool._processes or {}).values()] if eng._pool is not None else []


def run_study(cfg: StudyConfig, engine) -> float:
    """Wall time (s) of one study from scratch (a fresh folder) on a started engine."""
    with tempfile.TemporaryDirectory() as d:
        st = Study(cfg, d)
        t0 = time.perf_counter()
        st.prepare(engine)
        st.run(engine)
        dt = time.perf_counter() - t0
        assert len(st.results()) == cfg.subjects
    return dt


def _one_subject_memory(args) -> tuple[int, int]:
    """In a fresh process: RSS after a warm-up subject, and peak RSS after another (kB)."""
    warm, task = args
    _subject_task(*warm)
    before = psutil.Process().memory_info().rss // 1024
    _subject_task(*task)
    return before, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss


def subject_memory(cfg: StudyConfig) -> tuple[int, int]:
    specs = population(2, cfg.seed + 1, cfg.profiles)
    opts = {"quick": cfg.quick, "plant": cfg.plant}
    a = [(cfg.experiment, {"index": s.index, "profile": s.profile, "seed": s.seed, "params": s.params.model_dump()},
          opts) for s in specs]
    with mp.get_context("spawn").Pool(1) as pool:
        return pool.map(_one_subject_memory, [(a[0], a[1])])[0]


def curve(a, sizes: list[int], base: dict) -> None:
    """The scaling curve, local against dask, and the memory figures."""
    warm = StudyConfig(subjects=2 * a.workers, seed=99, quick=a.quick)
    rows, peaks, startup, engines = {}, {}, {}, {}
    with LocalEngine(a.workers) as loc, DaskEngine(a.workers) as dsk:  # both warm: load shifts hit both alike
        for name, eng in (("local", loc), ("dask", dsk)):
            t1 = time.perf_counter()
            run_study(warm, eng)
            startup[name] = time.perf_counter() - t1
            engines[name] = (eng, worker_pids(eng))
        for n in sizes:
            for rep in range(a.repeats):  # alternate the order; keep each engine's best
                for name in (("local", "dask") if rep % 2 == 0 else ("dask", "local")):
                    eng, pids = engines[name]
                    with PeakRSS(lambda: pids) as mem:
                        t = run_study(StudyConfig(subjects=n, **base), eng)
                    rows[(name, n)] = min(rows.get((name, n), float("inf")), t)
                    peaks[name] = max(peaks.get(name, 0), mem.peak)
            print(f"  {n:5d} subjects: local {rows[('local', n)]:7.2f} s, dask {rows[('dask', n)]:7.2f} s; {load_note()}",
                  flush=True)
    print(f"\nfusion study ({14 if a.quick else 30} cycles, the chain run twice per subject), "
          f"{a.workers} workers, best of {a.repeats}; first study on a new engine (imports, numba cache): "
          + ", ".join(f"{k} {v:.1f} s" for k, v in startup.items()))
    print(f"{'subjects':>9} {'local s':>9} {'dask s':>9} {'local subj/s':>13} {'dask subj/s':>12} {'dask/local':>11}")
    for n in sizes:
        lo, da = rows[("local", n)], rows[("dask", n)]
        print(f"{n:9d} {lo:9.2f} {da:9.2f} {n / lo:13.2f} {n / da:12.2f} {lo / da:11.2f}")
    print(f"peak memory of a study (this process + the engine's workers, up to {sizes[-1]} subjects): "
          + ", ".join(f"{k} {v / 2**20:.0f} MiB" for k, v in peaks.items()))
    before, peak = subject_memory(StudyConfig(subjects=1, **base))
    print(f"one subject in a warmed-up worker: RSS {before / 1024:.0f} MiB before, peak {peak / 1024:.0f} MiB "
          f"(+{(peak - before) / 1024:.1f} MiB for the subject)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max", type=int, default=32, help="largest study of the curve (powers of 2 up to it; 0: none)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--thousand", action="store_true", help="also the 1000-subject study on the local engine")
    ap.add_argument("--quick", action="store_true", help="quick sessions (smoke test of the bench)")
    ap.add_argument("--repeats", type=int, default=2, help="runs per size and engine (best kept)")
    a = ap.parse_args()
    print(f"machine: {cpu_name()}, {psutil.cpu_count()} cores, {psutil.virtual_memory().total / 2**30:.0f} GiB; "
          f"{load_note()}")
    sizes = [1 << k for k in range(a.max.bit_length()) if 1 << k <= a.max]
    base = dict(experiment="fusion", seed=0, quick=a.quick)
    if sizes:
        curve(a, sizes, base)
    if a.thousand:
        with LocalEngine(a.workers) as eng:
            t0 = time.perf_counter()
            run_study(StudyConfig(subjects=2 * a.workers, seed=98, quick=a.quick), eng)  # start the workers
            start = time.perf_counter() - t0
            pids = worker_pids(eng)
            cpu0 = cpu_seconds(pids)
            with PeakRSS(lambda: pids) as mem:
                t = run_study(StudyConfig(subjects=1000, **base), eng)
            cpu = cpu_seconds(pids) - cpu0
        print(f"1000-subject fusion study, local engine, {a.workers} workers: {t:.0f} s ({t / 60:.1f} min, "
              f"{1000 / t:.2f} subjects/s; the workers' start {start:.0f} s before it), peak memory "
              f"{mem.peak / 2**20:.0f} MiB; {load_note()}")
        print(f"  the workers' CPU time: {cpu:.0f} s, {cpu / 1000:.3f} s per subject; on {a.workers} otherwise idle "
              f"cores that would be {cpu / a.workers:.0f} s of wall time")


if __name__ == "__main__":
    main()
