"""Report pages for the control experiments: Table 2 (tracking), Table 3 (compliance), the
variable-damping comparison, and figures like the paper's Figs 10, 11 and 15."""

from __future__ import annotations

import html
from pathlib import Path

from .report import figures_html, fmt, save_figure  # first: selects matplotlib's Agg backend

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .control.types import JOINTS  # noqa: E402
from .experiments.compliance import PAPER_TABLE3, ComplianceResult  # noqa: E402
from .experiments.tracking import PAPER_TABLE2, TrackingResult  # noqa: E402
from .io.atomic import write_json  # noqa: E402


def tracking_figures(res: TrackingResult, out: Path) -> dict[str, str]:
    """Fig 10 (test signals) and Fig 11 (human-like with disturbance): reference and each controller."""
    names = {}
    for fig_name, keys in (("fig10", ("pulse", "triangle", "sine")), ("fig11", None)):
        any_logs = next(iter(res.logs.values()))
        scen = list(keys) if keys else [k for k in any_logs if k.startswith("human-like")][:1]
        fig, axs = plt.subplots(len(scen), 3, figsize=(11, 2.6 * len(scen)), squeeze=False)
        for r, s in enumerate(scen):
            for j, joint in enumerate(JOINTS):
                ax = axs[r, j]
                first = True
                for ctl, logs in res.logs.items():
                    log = logs[s]
                    if first:
                        ax.plot(log.t, np.degrees(log.q_ref[:, j]), "k--", lw=1, label="reference")
                        first = False
                    ax.plot(log.t, np.degrees(log.q[:, j]), lw=0.9, label=ctl)
                ax.set_title(f"{s}: {joint}", fontsize=9)
                ax.set_ylabel("angle (deg)")
        axs[0, 0].legend(fontsize=7)
        for ax in axs[-1]:
            ax.set_xlabel("time (s)")
        caption = ("Fig 10: pulse, triangular and sinusoidal references, no disturbance" if keys
                   else "Fig 11: human-like minimum-jerk trajectories with disturbance")
        names[caption] = save_figure(fig, out / f"{fig_name}_tracking.png")
    return names


def compliance_figures(res: ComplianceResult, out: Path) -> dict[str, str]:
    """Fig 15: interaction force against joint position, DE-SMC with the fused input."""
    fig, axs = plt.subplots(1, 3, figsize=(11, 3.2))
    for ax, joint in zip(axs, JOINTS):
        log = res.logs.get(joint)
        if log is None:
            continue
        j = JOINTS.index(joint)
        ax.plot(np.degrees(log.q[:, j]), log.measured_n[:, j], lw=0.6)
        ax.axhspan(-2.0, 2.0, color="0.85")
        ax.set_xlabel(f"{joint} angle (deg)")
        ax.set_ylabel("interaction force (N)")
    return {"Fig 15: force against position (DE-SMC, fused input); grey: the 2 N transition zone":
            save_figure(fig, out / "fig15_force_position.png")}


def tracking_section(res: TrackingResult, out: Path) -> str:
    """HTML for Table 2 beside the paper's, the tuning budget and gains; writes figures and JSON."""
    write_json(out / "table2.json", {"table2": res.table2, "fig10": res.fig10}, nan_as_null=True)
    rows = []
    for r in res.table2:
        p = PAPER_TABLE2[r["controller"]]
        j = JOINTS.index(r["joint"])
        rows.append(f"<tr><td>{r['controller']}</td><td>{r['joint']}</td><td>{fmt(r['max_abs_error_deg'])}</td>"
                    f"<td>{fmt(p['max'][j])}</td><td>{fmt(r['mean_abs_error_deg'])}</td><td>{fmt(p['mean'][j])}</td></tr>")
    tuned = "".join(f"<li>{t.name}: cost {t.cost:.4g}; " + ", ".join(f"{n} = {v:.4g}" for n, v in zip(t.names, t.gains))
                    + "</li>" for t in res.tuned)
    return f"""<h2>Table 2: tracking error (deg), ours beside the paper's</h2>
<p>Every controller was tuned by IPSO with the same budget ({res.budget} closed-loop evaluations) and the same
cost (ITAE of the joint error plus {res.effort_weight:g} x mean squared torque) on a training scenario
(a minimum-jerk sequence with disturbance), then evaluated on other minimum-jerk sequences and
disturbance seeds. Trajectories are minimum-jerk profiles within human ranges, not measured human motion.</p>
<table><tr><th>controller</th><th>joint</th><th>max</th><th>paper</th><th>mean</th><th>paper</th></tr>{''.join(rows)}</table>
<p>Tuned gains:</p><ul>{tuned}</ul>
{figures_html(tracking_figures(res, out))}"""


def compliance_section(res: ComplianceResult, out: Path) -> str:
    """HTML for Table 3 beside the paper's and the variable-damping comparison; writes figures and JSON."""
    write_json(out / "table3.json", {"table3": res.table3, "t_react_ms": res.t_react_ms,
                                     "variable_damping": res.variable_damping}, nan_as_null=True)
    rows = []
    for r in res.table3:
        p = PAPER_TABLE3[r["controller"]][JOINTS.index(r["joint"])]
        rows.append(f"<tr><td>{r['controller']}</td><td>{r['joint']}</td><td>{fmt(r['lambda'])}</td><td>{fmt(p)}</td>"
                    f"<td>{fmt(r['t_pos_ms'], 0)}</td><td>{fmt(r['t_neg_ms'], 0)}</td></tr>")
    vd = "".join(f"<tr><td>{r['joint']}</td><td>{r['damping']}</td><td>{fmt(r['lambda'])}</td>"
                 f"<td>{fmt(r['peak_jerk_rad_s3'], 0)}</td></tr>" for r in res.variable_damping)
    react = ", ".join(f"{j} {fmt(v, 0)} ms" for j, v in res.t_react_ms.items())
    return f"""<h2>Table 3: compliance coefficient (Eq 32), ours beside the paper's</h2>
<p>Active training, {res.cycles} intended pulses per joint, fused input at K = {res.gain:g}.
t_react (reference: measured force only, PD) = {react}; the paper assumed 400 ms.</p>
<table><tr><th>controller</th><th>joint</th><th>&lambda;</th><th>paper</th><th>t_pos (ms)</th><th>t_neg (ms)</th></tr>{''.join(rows)}</table>
<h2>Beyond the paper: variable-damping admittance (DE-SMC, fused input)</h2>
<table><tr><th>joint</th><th>damping</th><th>&lambda;</th><th>peak jerk (rad/s&sup3;)</th></tr>{vd}</table>
{figures_html(compliance_figures(res, out))}"""


def _ranking(values: dict[str, float], reverse: bool = False) -> str:
    order = sorted(values, key=lambda k: values[k], reverse=reverse)
    return " < ".join(order) if not reverse else " > ".join(order)


def reproduce_summary(fusion_res, track: TrackingResult, comp: ComplianceResult) -> str:
    """Table 1 beside the paper's and one computed line per difference for Tables 1-3."""
    from .experiments.fusion import PAPER_LEAD_MS, PAPER_TABLE1

    paper1 = {p["gain"]: p for p in PAPER_TABLE1}
    rows1 = "".join(
        f"<tr><td>{r['gain']:g}</td><td>{fmt(r['start_force_n'])}</td><td>{fmt(paper1[r['gain']]['start_force_n'])}</td>"
        f"<td>{fmt(r['end_force_n'])}</td><td>{fmt(paper1[r['gain']]['end_force_n'])}</td><td>{fmt(r['duration_s'], 3)}</td>"
        f"<td>{fmt(paper1[r['gain']]['duration_s'], 3)}</td><td>{fmt(r['lead_time_ms'], 1)}</td></tr>"
        for r in fusion_res.table1() if r["gain"] in paper1)
    lines = []
    k04 = next((r for r in fusion_res.table1() if abs(r["gain"] - 0.4) < 1e-9), None)
    if k04:
        lines.append(f"Lead time at K = 0.4: ours {fmt(k04['lead_time_ms'], 1)} ms, paper {PAPER_LEAD_MS} ms "
                     f"(start lead {fmt(k04['start_lead_ms'], 1)} ms, end lead {fmt(k04['end_lead_ms'], 1)} ms; see docs/results.md).")
        lines.append(f"End force at K = 0.4: ours {fmt(k04['end_force_n'])} N, paper {paper1[0.4]['end_force_n']} N.")
    for j, joint in enumerate(JOINTS):
        ours = {r["controller"]: r["mean_abs_error_deg"] for r in track.table2 if r["joint"] == joint}
        paper = {c: PAPER_TABLE2[c]["mean"][j] for c in PAPER_TABLE2}
        same = _ranking(ours) == _ranking(paper)
        lines.append(f"Table 2, {joint}, mean error ranking: ours {_ranking(ours)}, paper {_ranking(paper)}"
                     f"{'' if same else ' (differs)'}.")
        lam = {r["controller"]: r["lambda"] for r in comp.table3 if r["joint"] == joint}
        lam_p = {c: PAPER_TABLE3[c][j] for c in PAPER_TABLE3}
        same3 = _ranking(lam, True) == _ranking(lam_p, True)
        lines.append(f"Table 3, {joint}, lambda ranking: ours {_ranking(lam, True)}, paper {_ranking(lam_p, True)}"
                     f"{'' if same3 else ' (differs)'}; DE-SMC lambda ours {fmt(lam.get('DE-SMC', float('nan')))}, "
                     f"paper {fmt(lam_p['DE-SMC'])}.")
    items = "".join(f"<li>{html.escape(x)}</li>" for x in lines)
    return f"""<h2>Table 1: force-sEMG fusion (full report: <a href="fusion/index.html">fusion</a>)</h2>
<table><tr><th>K</th><th>start (N)</th><th>paper</th><th>end (N)</th><th>paper</th><th>duration (s)</th><th>paper</th>
<th>lead t<sub>a</sub> (ms)</th></tr>{rows1}</table>
<h2>Where we differ from the paper</h2><ul>{items}</ul>"""
