"""The session state machine: idle -> calibrating -> ready -> training <-> paused -> stopped,
and fault from anywhere. Every transition is recorded with its time (s) and reason."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum


class State(IntEnum):
    IDLE = 0
    CALIBRATING = 1
    READY = 2
    TRAINING = 3
    PAUSED = 4
    STOPPED = 5
    FAULT = 6


ALLOWED = {
    State.IDLE: {State.CALIBRATING, State.STOPPED},
    State.CALIBRATING: {State.READY, State.STOPPED},
    State.READY: {State.TRAINING, State.STOPPED},
    State.TRAINING: {State.PAUSED, State.STOPPED},
    State.PAUSED: {State.TRAINING, State.STOPPED},
    State.STOPPED: set(),
    State.FAULT: set(),
}


@dataclass(frozen=True)
class Transition:
    t_s: float
    src: State
    dst: State
    reason: str


class SessionStateMachine:
    """Current ``state`` and the ``history`` of transitions; ``on_change(transition)`` is called on each."""

    def __init__(self, on_change: Callable[[Transition], None] | None = None) -> None:
        self.state = State.IDLE
        self.history: list[Transition] = []
        self.on_change = on_change

    def to(self, dst: State, t_s: float, reason: str) -> None:
        """Move to ``dst`` (fault is allowed from any state but fault and stopped)."""
        src = self.state
        ok = dst in ALLOWED[src] or (dst is State.FAULT and src not in (State.FAULT, State.STOPPED))
        if not ok:
            raise RuntimeError(f"session state {src.name.lower()} -> {dst.name.lower()} is not allowed")
        self.state = dst
        tr = Transition(t_s, src, dst, reason)
        self.history.append(tr)
        if self.on_change is not None:
            self.on_change(tr)

    @property
    def ended(self) -> bool:
        return self.state in (State.STOPPED, State.FAULT)
