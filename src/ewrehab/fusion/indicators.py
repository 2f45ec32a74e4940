"""Indicators of the fusion experiment: Table 1 (start/end force, duration), lead time (Eq 31),
false onsets.

Segments are intervals of detected intention, built from the detector's start/stop events.
A fused segment is matched to the force-only segment it overlaps most (one to one); the lead
at the start is ``t_start(force only) - t_start(fused)`` and likewise at the end, so a positive
lead means the fused signal decided earlier. All times are in seconds, forces in newtons.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .intention import IntentEvent, IntentionDetector


@dataclass(frozen=True)
class Segment:
    """An interval of intended motion, s; ``direction`` is +1 or -1."""

    start_s: float
    end_s: float
    direction: int

    @property
    def duration_s(self) -> float:
        return self.end_s - self.start_s


def segments_from_events(events: list[IntentEvent], t_end_s: float) -> list[Segment]:
    """Pair start/stop events into segments; one still open at the end closes at ``t_end_s``."""
    segs: list[Segment] = []
    start: IntentEvent | None = None
    for ev in events:
        if ev.kind == "start":
            start = ev
        elif start is not None:
            segs.append(Segment(start.time_s, ev.time_s, start.direction))
            start = None
    if start is not None:
        segs.append(Segment(start.time_s, t_end_s, start.direction))
    return segs


def overlap(a: Segment, b: Segment) -> float:
    """Length (s) of the overlap of two segments, negative if they are apart."""
    return min(a.end_s, b.end_s) - max(a.start_s, b.start_s)


def match_segments(fused: list[Segment], reference: list[Segment]) -> list[tuple[int, int]]:
    """One-to-one pairs (i_fused, i_reference) of same-direction overlapping segments, greedy by overlap."""
    cands = [
        (overlap(f, r), i, j)
        for i, f in enumerate(fused)
        for j, r in enumerate(reference)
        if f.direction == r.direction and overlap(f, r) > 0
    ]
    used_f: set[int] = set()
    used_r: set[int] = set()
    pairs = []
    for _, i, j in sorted(cands, reverse=True):
        if i not in used_f and j not in used_r:
            pairs.append((i, j))
            used_f.add(i)
            used_r.add(j)
    return sorted(pairs)


@dataclass(frozen=True)
class CycleLead:
    """Lead of the fused detector over the force-only one for one cycle, s."""

    fused: Segment
    force_only: Segment

    @property
    def start_lead_s(self) -> float:
        return self.force_only.start_s - self.fused.start_s

    @property
    def end_lead_s(self) -> float:
        return self.force_only.end_s - self.fused.end_s

    @property
    def lead_s(self) -> float:
        """Eq 31's per-cycle term (t_start + t_end) / 2."""
        return 0.5 * (self.start_lead_s + self.end_lead_s)


@dataclass(frozen=True)
class FusionIndicators:
    """Table 1 row plus lead time and false onsets for one fused signal."""

    start_force_n: float
    end_force_n: float
    duration_s: float
    lead_time_s: float
    start_lead_s: float
    end_lead_s: float
    cycles: int
    false_onsets: int
    leads: tuple[CycleLead, ...]


def cycle_leads(fused: list[Segment], force_only: list[Segment],
                pairs: list[tuple[int, int]] | None = None) -> tuple[CycleLead, ...]:
    """The leads of the matched cycles (``pairs`` from :func:`match_segments`, matched here if None)."""
    pairs = match_segments(fused, force_only) if pairs is None else pairs
    return tuple(CycleLead(fused[i], force_only[j]) for i, j in pairs)


def evaluate_fusion(t_s: np.ndarray, measured_n: np.ndarray, fused: list[Segment],
                    force_only: list[Segment]) -> FusionIndicators:
    """Table 1 indicators and Eq 31 lead for fused segments against force-only segments.

    The start and end forces are the measured force, interpolated at the fused segment's
    start and end instants, averaged over the matched cycles. Unmatched fused segments are
    false onsets.
    """
    pairs = match_segments(fused, force_only)
    leads = cycle_leads(fused, force_only, pairs)
    matched = [fused[i] for i, _ in pairs]
    nan = float("nan")
    if matched:
        starts = np.interp([s.start_s for s in matched], t_s, measured_n)
        ends = np.interp([s.end_s for s in matched], t_s, measured_n)
        row = (float(np.mean(np.abs(starts))), float(np.mean(np.abs(ends))),
               float(np.mean([s.duration_s for s in matched])))
        lead = (float(np.mean([c.lead_s for c in leads])), float(np.mean([c.start_lead_s for c in leads])),
                float(np.mean([c.end_lead_s for c in leads])))
    else:
        row = (nan, nan, nan)
        lead = (nan, nan, nan)
    return FusionIndicators(*row, *lead, cycles=len(pairs), false_onsets=len(fused) - len(pairs), leads=leads)


class LeadMeter:
    """Eq 31's lead of a live session, streaming: the fused and the measured handle force (N) of
    one joint go, once per control tick at ``fs_hz``, through two detectors of the same
    parameters (those of :class:`~ewrehab.fusion.intention.IntentionDetector`), and
    :meth:`result` scores the fused segments against the force-only ones as
    :func:`evaluate_fusion` does for the fusion experiment. Times are from the first update, s."""

    def __init__(self, fs_hz: float, **detector) -> None:
        self.fs_hz = fs_hz
        self.fused = IntentionDetector(fs_hz, **detector)
        self.measured = IntentionDetector(fs_hz, **detector)
        self.n = 0

    def update(self, fused_n: float, measured_n: float) -> None:
        """One tick's fused and measured force, N."""
        self.fused.step(fused_n)
        self.measured.step(measured_n)
        self.n += 1

    @staticmethod
    def undefined() -> dict:
        """The keys of :meth:`result` where the lead is not defined (no sEMG): no figure, no cycle."""
        return {"lead_time_s": None, "start_lead_s": None, "end_lead_s": None, "cycles": 0, "false_onsets": 0}

    def result(self) -> dict:
        """Mean lead and its start and end parts (s; None without a matched cycle), matched
        cycles, and false onsets (fused segments with no force-only counterpart)."""
        t_end = self.n / self.fs_hz
        fused = segments_from_events(self.fused.events, t_end)
        leads = cycle_leads(fused, segments_from_events(self.measured.events, t_end))
        out = self.undefined() | {"cycles": len(leads), "false_onsets": len(fused) - len(leads)}
        if leads:
            out["lead_time_s"] = float(np.mean([c.lead_s for c in leads]))
            out["start_lead_s"] = float(np.mean([c.start_lead_s for c in leads]))
            out["end_lead_s"] = float(np.mean([c.end_lead_s for c in leads]))
        return out
