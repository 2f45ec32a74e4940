"""Shared helpers of the runtime tests: short simulated sessions, as fast as possible."""
from pathlib import Path

import numpy as np

from ewrehab.runtime.config import RunConfig, with_overrides
from ewrehab.runtime.session import Session
from ewrehab.storage.session_file import read_session

DT = 1e-3


def short_config(**over):
    base = {"session.realtime": False, "session.duration_s": 2.0, "calibration.force_model_contractions": 0,
            "calibration.rest_s": 0.7}
    base.update(over)
    return with_overrides(RunConfig(), base)


def run_short(tmp_path: Path, faults=(), name="s", **over):
    """Run a short session; returns (result, session data as read back, the session)."""
    folder = tmp_path / name
    s = Session(short_config(**over), folder, faults=faults)
    r = s.run()
    return r, read_session(folder), s


def assert_recording_complete(data, n_ticks=None, realtime=False):
    """Every tick from the first is in the recording: one period apart on the simulated clock;
    in real time, in order and as many as the clock counted."""
    t = data.streams["tick"]["t_s"]
    assert len(t) > 0
    if realtime:
        assert np.all(np.diff(t) > 0)
        assert len(t) == data.meta["end"]["timing"]["ticks"]
        return t
    np.testing.assert_allclose(np.diff(t), DT, atol=1e-9)
    assert abs(t[0] - DT) < 1e-9
    if n_ticks is not None:
        assert len(t) == n_ticks
    return t


def event_times(data, kind):
    return [e["t_s"] for e in data.events if e["kind"] == kind]
