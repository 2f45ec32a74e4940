"""Command line: ``ewrehab fusion | calibrate | fuse``.

User errors (bad files, columns, units, parameters) print one line to stderr and exit with
code 2; nothing already written is removed.
"""

from __future__ import annotations

import functools
import json
import math
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from pydantic import ValidationError
from rich.console import Console
from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
from rich.table import Table

from .errors import UserInputError

app = typer.Typer(add_completion=False, no_args_is_help=True, context_settings={"help_option_names": ["-h", "--help"]},
                  help="ewrehab: force-sEMG intention fusion for an elbow-wrist rehabilitation robot.")
err = Console(stderr=True)
out = Console()


def _print_version(value: bool) -> None:
    if value:
        from . import __version__

        sys.stdout.write(f"ewrehab {__version__}\n")
        raise typer.Exit()


@app.callback()
def _root(version: Annotated[bool, typer.Option("--version", callback=_print_version, is_eager=True,
                                                help="print the version and exit")] = False) -> None:
    pass


def _one_line(e: BaseException) -> str:
    if isinstance(e, ValidationError):
        first = e.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()))
        return f"invalid parameter {where}: {first.get('msg', '')}".strip()
    return " ".join(str(e).split()) or type(e).__name__


def user_errors(fn):
    """Turn user errors into a one-line message and exit code 2."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except (UserInputError, ValidationError, OSError) as e:
            err.print(f"error: {_one_line(e)}", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(2) from None
    return wrapper


def _clean(v):
    """JSON-safe value: NaN/inf become null."""
    if isinstance(v, float) and not math.isfinite(v):
        return None
    if isinstance(v, dict):
        return {k: _clean(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_clean(x) for x in v]
    return v


def _print_json(obj) -> None:
    sys.stdout.write(json.dumps(_clean(obj)) + "\n")


def _f(v, nd=2) -> str:
    return "n/a" if v is None or not math.isfinite(v) else f"{v:.{nd}f}"


@app.command()
@user_errors
def fusion(
    seed: Annotated[int, typer.Option(help="virtual subject seed")] = 0,
    cycles: Annotated[int, typer.Option(help="force cycles (the first 10 calibrate)")] = 30,
    out_dir: Annotated[Path, typer.Option("--out", help="report folder")] = Path("report"),
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    rms_window_ms: Annotated[float, typer.Option(help="Eq 16 RMS window, ms")] = 100.0,
    threshold: Annotated[float, typer.Option(help="intention threshold, N")] = 2.0,
) -> None:
    """Run the fusion experiment on the virtual subject: Table 1 and the lead time (Eq 31)."""
    from .experiments.fusion import PAPER_LEAD_MS, PAPER_TABLE1, FusionExperimentConfig, run_fusion_experiment, total_samples
    from .fusion.chain import ChainConfig
    from .report import write_report

    cfg = FusionExperimentConfig(seed=seed, cycles=cycles,
                                 chain=ChainConfig(min_duration_ms=20.0, rms_window_ms=rms_window_ms,
                                                   threshold_n=threshold))
    show = not as_json and err.is_terminal
    with Progress(TextColumn("fusion"), BarColumn(), TimeRemainingColumn(), console=err, disable=not show) as bar:
        task = bar.add_task("fusion", total=total_samples(cfg))
        result = run_fusion_experiment(cfg, progress=lambda n: bar.advance(task, n))
    index = write_report(result, out_dir)
    rows = result.table1()
    if as_json:
        _print_json({"table1": [{k: r[k] for k in ("gain", "start_force_n", "end_force_n", "duration_s", "lead_time_ms",
                                                   "start_lead_ms", "end_lead_ms", "cycles", "false_onsets")} for r in rows],
                     "naive_per_sample": result.naive.row() if result.naive else None,
                     "paper_table1": PAPER_TABLE1, "paper_lead_time_ms": PAPER_LEAD_MS,
                     "model": result.model.to_dict(), "report": str(index)})
        return
    paper = {p["gain"]: p for p in PAPER_TABLE1}
    t = Table(title=f"Table 1 (seed {seed}, {cycles} cycles; paper in brackets)")
    for col in ("K", "start force (N)", "end force (N)", "duration (s)", "lead (ms)", "start/end lead (ms)", "cycles"):
        t.add_column(col, justify="right")
    for r in rows:
        p = paper.get(r["gain"], {})
        t.add_row(f"{r['gain']:g}", f"{_f(r['start_force_n'])} [{_f(p.get('start_force_n', math.nan))}]",
                  f"{_f(r['end_force_n'])} [{_f(p.get('end_force_n', math.nan))}]",
                  f"{_f(r['duration_s'], 3)} [{_f(p.get('duration_s', math.nan), 3)}]", _f(r["lead_time_ms"], 1),
                  f"{_f(r['start_lead_ms'], 1)} / {_f(r['end_lead_ms'], 1)}", str(r["cycles"]))
    out.print(t)
    best = next(r for r in rows if abs(r["gain"] - 0.4) < 1e-9) if any(abs(r["gain"] - 0.4) < 1e-9 for r in rows) else rows[0]
    out.print(f"lead time at K = {best['gain']:g}: {_f(best['lead_time_ms'], 1)} ms (paper: {PAPER_LEAD_MS} ms)")
    if result.naive:
        out.print(f"same gain applied per sample (naive): {_f(result.naive.row()['lead_time_ms'], 1)} ms")
    out.print(f"report: {index}")


def _signal_chain_config(fs_hz: float, rms_window_ms: float, notch_hz: Optional[float], **kw):
    from .fusion.chain import ChainConfig

    return ChainConfig(fs_hz=fs_hz, rms_window_ms=rms_window_ms, notch_hz=notch_hz, **kw)


@app.command()
@user_errors
def calibrate(
    rec_path: Annotated[Path, typer.Argument(metavar="REC", help="recording: CSV, Parquet or XDF")],
    emg: Annotated[str, typer.Option(help="sEMG column")],
    force: Annotated[str, typer.Option(help="force column (N)")],
    model_out: Annotated[Path, typer.Option("--out", help="model JSON to write")] = Path("model.json"),
    fs: Annotated[Optional[float], typer.Option("--fs", help="sampling rate, Hz, if there is no time column")] = None,
    emg_unit: Annotated[Optional[str], typer.Option(help="V, mV or uV, when the column name has no suffix")] = None,
    force_unit: Annotated[Optional[str], typer.Option(help="N or kN, when the column name has no suffix")] = None,
    rms_window_ms: Annotated[float, typer.Option(help="Eq 16 RMS window, ms")] = 100.0,
    notch_hz: Annotated[Optional[float], typer.Option(help="mains notch, Hz (0 for none)")] = 50.0,
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Fit the quadratic sEMG RMS -> force model (Eq 16) on a recording."""
    from .io.recordings import load_recording
    from .sensing.emg_force import QuadraticForceModel

    rec = load_recording(rec_path, [emg], force, fs_hz=fs, emg_unit=emg_unit, force_unit=force_unit,
                         min_duration_s=2 * rms_window_ms * 1e-3)
    cc = _signal_chain_config(rec.fs_hz, rms_window_ms, notch_hz or None)
    model = QuadraticForceModel(muscle=rec.emg_names[0]).fit(cc.emg_rms(rec.emg[:, 0]), rec.force)
    d = model.save(model_out, extra={"fs_hz": rec.fs_hz, "rms_window_ms": rms_window_ms, "notch_hz": cc.notch_hz})
    if as_json:
        _print_json(d | {"out": str(model_out)})
    else:
        a0, a1, a2 = model.coef_
        out.print(f"F = {a0:.4g} + {a1:.4g}*RMS + {a2:.4g}*RMS^2 (RMS in V), R^2 = {model.r2_:.3f}, "
                  f"residual SD = {model.residual_sd_n:.3f} N, n = {model.n_samples_}")
        out.print(f"model: {model_out}")


@app.command()
@user_errors
def fuse(
    rec_path: Annotated[Path, typer.Argument(metavar="REC", help="recording: CSV, Parquet or XDF")],
    model_path: Annotated[Path, typer.Option("--model", help="model JSON from `ewrehab calibrate`")],
    gain: Annotated[float, typer.Option(help="Kalman gain per fusion period, (0, 1]")] = 0.4,
    threshold: Annotated[float, typer.Option(help="intention threshold, force units (N)")] = 2.0,
    fs: Annotated[Optional[float], typer.Option("--fs", help="sampling rate, Hz, if there is no time column")] = None,
    emg: Annotated[Optional[str], typer.Option(help="sEMG column (default: the model's)")] = None,
    force: Annotated[str, typer.Option(help="force column (N)")] = "force",
    emg_unit: Annotated[Optional[str], typer.Option(help="V, mV or uV, when the column name has no suffix")] = None,
    force_unit: Annotated[Optional[str], typer.Option(help="N or kN, when the column name has no suffix")] = None,
    fusion_period_ms: Annotated[float, typer.Option(help="period over which the gain applies, ms")] = 50.0,
    hysteresis: Annotated[float, typer.Option(help="intention hysteresis, N")] = 0.0,
    min_duration_ms: Annotated[float, typer.Option(help="intention minimum duration, ms")] = 20.0,
    fused_out: Annotated[Path, typer.Option("--out", help="CSV of the fused force and intent")] = Path("fused.csv"),
    as_json: Annotated[bool, typer.Option("--json")] = False,
) -> None:
    """Run the sensing and fusion chain on a recording; write the fused force and events."""
    import pandas as pd

    from .experiments.metrics import evaluate_fusion, segments_from_events
    from .fusion.chain import FusedChannel, IntentionChain
    from .fusion.intention import detect_intention
    from .io.recordings import load_recording
    from .sensing.emg_force import QuadraticForceModel

    model = QuadraticForceModel.load(model_path)
    meta = model.extra_
    rms_window_ms = float(meta.get("rms_window_ms", 100.0))
    rec = load_recording(rec_path, [emg or model.muscle], force, fs_hz=fs, emg_unit=emg_unit, force_unit=force_unit,
                         min_duration_s=2 * rms_window_ms * 1e-3)
    cc = _signal_chain_config(rec.fs_hz, rms_window_ms, meta.get("notch_hz", 50.0), gain=gain,
                              fusion_period_ms=fusion_period_ms, threshold_n=threshold, hysteresis_n=hysteresis,
                              min_duration_ms=min_duration_ms)
    chain = IntentionChain(cc, [FusedChannel(rec.emg_names[0], [(0, model)])], n_emg=1)
    chain.reset(f0=float(rec.force[0]))
    res = chain.process_block(rec.emg, f_measured=rec.force.reshape(-1, 1))
    t_end = float(rec.t[-1])
    fused_segs = segments_from_events(chain.events[0], t_end)
    force_segs = segments_from_events(detect_intention(rec.force, rec.fs_hz, threshold=threshold, hysteresis=hysteresis,
                                                       min_duration_ms=min_duration_ms)[1], t_end)
    ind = evaluate_fusion(rec.t, rec.force, fused_segs, force_segs)
    pd.DataFrame({"time_s": rec.t, "force_n": rec.force, "emg_force_n": res.f_emg[:, 0], "fused_n": res.fused[:, 0],
                  "intent": res.intent[:, 0]}).to_csv(fused_out, index=False)
    events_path = fused_out.with_name(fused_out.stem + "_events.csv")
    pd.DataFrame([{"kind": e.kind, "direction": e.direction, "time_s": e.time_s} for e in chain.events[0]],
                 columns=["kind", "direction", "time_s"]).to_csv(events_path, index=False)
    summary = {
        "lead_time_ms": 1e3 * ind.lead_time_s, "start_lead_ms": 1e3 * ind.start_lead_s,
        "end_lead_ms": 1e3 * ind.end_lead_s, "cycles": ind.cycles, "false_onsets": ind.false_onsets,
        "start_force_n": ind.start_force_n, "end_force_n": ind.end_force_n, "duration_s": ind.duration_s,
        "gain": gain, "threshold_n": threshold, "fs_hz": rec.fs_hz,
        "per_cycle": [{"fused_start_s": c.fused.start_s, "fused_end_s": c.fused.end_s,
                       "force_only_start_s": c.force_only.start_s, "force_only_end_s": c.force_only.end_s,
                       "start_lead_ms": 1e3 * c.start_lead_s, "end_lead_ms": 1e3 * c.end_lead_s} for c in ind.leads],
        "notes": rec.notes, "out": str(fused_out), "events": str(events_path),
    }
    if as_json:
        _print_json(summary)
    else:
        out.print(f"{ind.cycles} cycles, lead {_f(summary['lead_time_ms'], 1)} ms (start {_f(summary['start_lead_ms'], 1)}, "
                  f"end {_f(summary['end_lead_ms'], 1)}), false onsets {ind.false_onsets}")
        out.print(f"fused force: {fused_out}; events: {events_path}")


def _progress_printer(show: bool):
    return (lambda msg: err.print(f"[dim]{msg}[/dim]")) if show else None


def _table2_rows(res) -> list[dict]:
    return [{k: r[k] for k in ("controller", "joint", "max_abs_error_deg", "mean_abs_error_deg")} for r in res.table2]


def _table3_rows(res) -> list[dict]:
    return [{k: r[k] for k in ("controller", "joint", "lambda", "t_pos_ms", "t_neg_ms")} for r in res.table3]


def _print_table(title: str, rows: list[dict], cols: list[str]) -> None:
    t = Table(title=title)
    for c in cols:
        t.add_column(c, justify="right")
    for r in rows:
        t.add_row(*[r[c] if isinstance(r[c], str) else _f(r[c]) for c in cols])
    out.print(t)


@app.command()
@user_errors
def tracking(
    seed: Annotated[int, typer.Option(help="plant model-error and tuner seed")] = 0,
    quick: Annotated[bool, typer.Option(help="a few seconds of simulation, tiny tuning budget")] = False,
    out_dir: Annotated[Path, typer.Option("--out", help="report folder")] = Path("report/tracking"),
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Tune PD, AF-PID and DE-SMC by one IPSO budget, then Table 2 on other scenarios (Figs 10-11)."""
    from .experiments.tracking import run_tracking, tune_controllers
    from .report import write_page
    from .report_control import tracking_section

    prog = _progress_printer(not as_json and err.is_terminal)
    tuning = tune_controllers(seed=seed, quick=quick, progress=prog)
    res = run_tracking(tuning, seed=seed, quick=quick, progress=prog)
    out_dir.mkdir(parents=True, exist_ok=True)
    index = write_page(out_dir, "Trajectory tracking", tracking_section(res, out_dir))
    if as_json:
        _print_json({"table2": _table2_rows(res), "fig10": res.fig10, "budget": res.budget,
                     "tuned": [{"controller": t.name, "gains": dict(zip(t.names, t.gains.tolist())), "cost": t.cost}
                               for t in res.tuned], "report": str(index)})
        return
    _print_table("Table 2: tracking error (deg)", _table2_rows(res),
                 ["controller", "joint", "max_abs_error_deg", "mean_abs_error_deg"])
    out.print(f"report: {index}")


@app.command()
@user_errors
def compliance(
    seed: Annotated[int, typer.Option(help="virtual subject (and plant) seed")] = 0,
    quick: Annotated[bool, typer.Option(help="a few seconds of simulation, tiny tuning budget")] = False,
    gain: Annotated[float, typer.Option(help="Kalman gain of the fused input")] = 0.4,
    out_dir: Annotated[Path, typer.Option("--out", help="report folder")] = Path("report/compliance"),
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Active training per joint: t_pos, t_neg and lambda (Eq 32, Table 3); variable damping."""
    from .experiments.compliance import run_compliance
    from .experiments.tracking import tune_controllers
    from .fusion.chain import ChainConfig
    from .report import write_page
    from .report_control import compliance_section

    ChainConfig(gain=gain)  # reject a bad gain before the long tuning
    prog = _progress_printer(not as_json and err.is_terminal)
    tuning = tune_controllers(seed=seed, quick=quick, progress=prog)
    res = run_compliance(tuning.controllers, tuning.controllers["PD"], seed=seed, quick=quick, gain=gain, progress=prog)
    out_dir.mkdir(parents=True, exist_ok=True)
    index = write_page(out_dir, "Compliance control", compliance_section(res, out_dir))
    if as_json:
        _print_json({"table3": _table3_rows(res), "t_react_ms": res.t_react_ms,
                     "variable_damping": res.variable_damping, "report": str(index)})
        return
    _print_table("Table 3: compliance coefficient", _table3_rows(res), ["controller", "joint", "lambda", "t_pos_ms", "t_neg_ms"])
    out.print("t_react: " + ", ".join(f"{j} {_f(v, 0)} ms" for j, v in res.t_react_ms.items()))
    out.print(f"report: {index}")


@app.command()
@user_errors
def reproduce(
    seed: Annotated[int, typer.Option(help="subject, plant and tuner seed")] = 0,
    quick: Annotated[bool, typer.Option(help="short runs for a smoke test")] = False,
    out_dir: Annotated[Path, typer.Option("--out", help="report folder")] = Path("report"),
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
) -> None:
    """Fusion, tracking and compliance: Tables 1-3 beside the paper's in one report."""
    from .experiments.compliance import run_compliance
    from .experiments.fusion import FusionExperimentConfig, run_fusion_experiment
    from .experiments.tracking import run_tracking, tune_controllers
    from .report import write_page, write_report
    from .report_control import compliance_section, reproduce_summary, tracking_section

    prog = _progress_printer(not as_json and err.is_terminal)
    fusion_res = run_fusion_experiment(FusionExperimentConfig(seed=seed, cycles=14 if quick else 30))
    write_report(fusion_res, out_dir / "fusion")
    if prog:
        prog("fusion done")
    tuning = tune_controllers(seed=seed, quick=quick, progress=prog)
    track = run_tracking(tuning, seed=seed, quick=quick, progress=prog)
    comp = run_compliance(tuning.controllers, tuning.controllers["PD"], seed=seed, quick=quick, progress=prog)
    out_dir.mkdir(parents=True, exist_ok=True)
    body = (reproduce_summary(fusion_res, track, comp) + tracking_section(track, out_dir)
            + compliance_section(comp, out_dir))
    index = write_page(out_dir, "ewrehab: the paper's Tables 1-3 from simulation", body)
    if as_json:
        _print_json({"table1": fusion_res.table1(), "table2": _table2_rows(track), "table3": _table3_rows(comp),
                     "t_react_ms": comp.t_react_ms, "variable_damping": comp.variable_damping, "report": str(index)})
        return
    _print_table("Table 1", fusion_res.table1(), ["gain", "start_force_n", "end_force_n", "duration_s", "lead_time_ms"])
    _print_table("Table 2 (deg)", _table2_rows(track), ["controller", "joint", "max_abs_error_deg", "mean_abs_error_deg"])
    _print_table("Table 3", _table3_rows(comp), ["controller", "joint", "lambda", "t_pos_ms", "t_neg_ms"])
    out.print(f"report: {index}")


def main() -> None:
    """Console entry point."""
    app()
