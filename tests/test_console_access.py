"""The console's access rules: loopback needs no login; any other address needs a token, on
every request (tests/console_inner, inside ``../shared/bin/loopback-only`` so that a server on
0.0.0.0 reaches nothing but this machine)."""

from typer.testing import CliRunner

from ewrehab.cli import app
from ewrehab.cli_console import is_loopback
from loopback import run_inner_pytest


def test_loopback_addresses():
    assert all(is_loopback(h) for h in ("127.0.0.1", "127.3.0.9", "::1", "localhost"))
    assert not any(is_loopback(h) for h in ("0.0.0.0", "::", "192.0.2.7", "console.local"))


def test_bad_console_options_are_one_line_errors(tmp_path):
    r = CliRunner().invoke(app, ["console", "--host", "0.0.0.0", "--data-dir", str(tmp_path)], env={"EWREHAB_CONSOLE_TOKEN": ""})
    assert r.exit_code == 2 and "not loopback: give --token" in r.output
    r = CliRunner().invoke(app, ["console", "--token", "short", "--data-dir", str(tmp_path)])
    assert r.exit_code == 2 and "at least 16 characters" in r.output
    r = CliRunner().invoke(app, ["console", "--stream-hz", "500", "--data-dir", str(tmp_path)])
    assert r.exit_code == 2 and "--stream-hz must be from 20 to 60" in r.output


def test_token_required_off_loopback_inside_loopback_only(tmp_path):
    r = run_inner_pytest(tmp_path, "tests/console_inner", timeout_s=300)
    assert "2 passed" in r.stdout and "skipped" not in r.stdout, r.stdout
