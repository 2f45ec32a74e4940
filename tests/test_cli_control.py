"""End to end: the control experiments from the CLI, short runs."""
import json

import pytest
from typer.testing import CliRunner

from ewrehab.cli import app

runner = CliRunner()
JOINTS = {"elbow", "wrist", "radioulnar"}
LAMBDA_JOINTS = {"elbow", "radioulnar"}  # the joints with an sEMG channel
CONTROLLERS = {"PD", "AF-PID", "DE-SMC", "DE-SMC-BL"}


def test_tracking_quick_json(tmp_path):
    r = runner.invoke(app, ["tracking", "--quick", "--json", "--out", str(tmp_path / "t")])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    rows = res["table2"]
    assert {(x["controller"], x["joint"]) for x in rows} == {(c, j) for c in CONTROLLERS for j in JOINTS}
    for x in rows:
        assert 0.0 <= x["mean_abs_error_deg"] <= x["max_abs_error_deg"] < 10.0
    # budgets grow with the number of gains (6, 24, 12, 15)
    b = res["budgets"]
    assert b["PD"] < b["DE-SMC"] < b["DE-SMC-BL"] < b["AF-PID"] and {t["controller"] for t in res["tuned"]} == CONTROLLERS
    assert (tmp_path / "t" / "index.html").is_file() and (tmp_path / "t" / "fig10_tracking.png").is_file()


def test_compliance_quick_json(tmp_path):
    r = runner.invoke(app, ["compliance", "--quick", "--json", "--out", str(tmp_path / "c")])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert {(x["controller"], x["joint"]) for x in res["table3"]} == {(c, j) for c in CONTROLLERS for j in LAMBDA_JOINTS}
    assert set(res["t_react_ms"]) == LAMBDA_JOINTS
    for j, v in res["t_react_ms"].items():
        assert 20.0 < v < 1000.0, j
    for x in res["table3"]:
        assert x["lambda"] is None or 0.2 < x["lambda"] < 5.0
    assert {(v["joint"], v["damping"]) for v in res["variable_damping"]} == {(j, d) for j in LAMBDA_JOINTS
                                                                             for d in ("constant", "variable")}
    assert {r["emd_ms"] for r in res["sweep"]} == {30.0, 60.0}
    assert (tmp_path / "c" / "fig15_force_position.png").is_file()


@pytest.mark.parametrize("args", [["tracking", "--seed", "x"], ["compliance", "--gain", "0"]])
def test_bad_options_exit_2(args, tmp_path):
    r = runner.invoke(app, args + ["--quick", "--out", str(tmp_path / "o")])
    assert r.exit_code == 2 and "Traceback" not in r.output


def test_reproduce_quick_writes_one_report_with_tables_1_to_3(tmp_path):
    r = runner.invoke(app, ["reproduce", "--quick", "--json", "--out", str(tmp_path / "r")])
    assert r.exit_code == 0, r.output
    res = json.loads(r.output)
    assert len(res["table1"]) == 5 and len(res["table2"]) == 12 and len(res["table3"]) == 8
    page = (tmp_path / "r" / "index.html").read_text()
    for needle in ("Table 1", "Table 2", "Table 3", "paper", "Where we differ from the paper", "variable-damping",
                   "Made by ewrehab", "Plant imperfections", "actuation delay", "Tuning convergence"):
        assert needle in page
    assert page.index("Made by ewrehab") < page.index("Table 1")  # the first lines say what made the report
    assert (tmp_path / "r" / "fusion" / "index.html").is_file()
