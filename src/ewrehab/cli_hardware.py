"""Command line for devices: ``ewrehab stream-sim`` (the virtual subject as LSL streams) and
``ewrehab devices`` (the LSL streams and CANopen nodes this machine can see)."""

from __future__ import annotations

import sys
from typing import Annotated

import typer

from .cli import app, out, user_errors


@app.command("stream-sim")
@user_errors
def stream_sim(
    seed: Annotated[int, typer.Option(help="virtual subject seed")] = 0,
    rate_hz: Annotated[float, typer.Option(help="sampling rate of both streams, Hz")] = 1000.0,
    duration: Annotated[float, typer.Option(help="how long to stream, s")] = 3600.0,
    emg_name: Annotated[str, typer.Option(help="name of the sEMG stream ('' for none)")] = "ewrehab-sim-emg",
    force_name: Annotated[str, typer.Option(help="name of the handle-force stream ('' for none)")] = "ewrehab-sim-force",
) -> None:
    """Publish the virtual subject's sEMG (V) and handle force (N) as LSL streams, in real time."""
    from .errors import UserInputError
    from .hardware.peers.lsl_sim import stream_subject

    if not (rate_hz > 0 and duration > 0):
        raise UserInputError("--rate-hz and --duration must be positive")
    def ready():
        out.print(f"streaming {emg_name or '-'} / {force_name or '-'} at {rate_hz:g} Hz for {duration:g} s (Ctrl-C ends)")
        sys.stdout.flush()

    try:
        n = stream_subject(seed, rate_hz, duration, emg_name=emg_name or None, force_name=force_name or None,
                           on_ready=ready)
    except KeyboardInterrupt:
        return
    out.print(f"pushed {n} samples per stream")
