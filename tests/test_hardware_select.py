"""Choosing the inputs: the configuration rules and the one-line errors of ``ewrehab run``."""

import pytest
from typer.testing import CliRunner

from ewrehab.cli import app
from ewrehab.errors import UserInputError
from ewrehab.hardware.select import BackendSection, check_mode
from ewrehab.runtime.config import RunConfig, with_overrides


def _run(*args):
    return CliRunner().invoke(app, ["run", "--quiet", *args])


def test_auto_is_sim_on_the_simulated_robot_and_none_on_drives():
    b = BackendSection()
    assert (b.source("emg"), b.source("force")) == ("sim", "sim") and not b.uses_devices()
    b = BackendSection(robot="canopen")
    assert (b.source("emg"), b.source("force")) == ("none", "none") and b.uses_devices()
    check_mode(b, "passive", True)
    with pytest.raises(UserInputError, match="--emg none: active mode needs sEMG; only passive runs without"):
        check_mode(b, "active", True)
    with pytest.raises(UserInputError, match="--force none: resistive mode needs the handle force"):
        check_mode(BackendSection(robot="canopen", emg="lsl:amp"), "resistive", True)
    with pytest.raises(UserInputError, match="real time"):
        check_mode(BackendSection(emg="lsl:amp"), "active", False)
    # a real amplifier with the simulated robot is fine; overriding the drives later re-resolves auto
    assert BackendSection(emg="lsl:amp").source("force") == "sim"
    cfg = with_overrides(RunConfig(), {"backend.robot": "canopen"})
    assert cfg.backend.source("emg") == "none"


@pytest.mark.parametrize("args, msg", [
    (["--emg", "sim", "--drives", "canopen"], "emg = sim needs the simulated robot"),
    (["--force", "usb:1"], "force: String should match pattern"),
    (["--emg", "none", "--mode", "active"], "--emg none: active mode needs sEMG"),
    (["--drives", "canopen", "--node-ids", "1,2,3,4"], "--node-ids takes up to 3"),
    (["--drives", "canopen", "--node-ids", "0"], "at least one joint needs a drive"),
    (["--drive-mode", "velocity"], "drive_mode"),
    (["--can-interface", "carrier-pigeon"], "can_interface"),
    (["--emg", "lsl:amp", "--realtime", "off"], "devices run in real time"),
    (["--drives", "canopen", "--mode", "passive", "--can-interface", "socketcan", "--can-channel", "vcan9"],
     "CAN bus socketcan:vcan9: cannot open"),
])
def test_run_device_errors_are_one_line_exit_2(tmp_path, args, msg):
    r = _run("--data-dir", str(tmp_path), "--duration", "1", *args)
    assert r.exit_code == 2, r.output
    assert msg in r.output and "Traceback" not in r.output
