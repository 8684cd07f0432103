"""The robot's runtime on a recorded drive, without torch: the dry run of an exported FlowNav
gives the commands the PyTorch model gave on the same bag (tests/robot/make_fixture.py), to
1e-4. On the robot's Python 3.10 venv torch is not installed at all; .ci/run hands this test
the drive it made with the main venv (FLOWNAV_ROBOT_FIXTURE)."""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

import pytest

from flownav_minimal.deploy.__main__ import main

TOL = 1e-4


@pytest.fixture(scope="module")
def drive(tmp_path_factory) -> Path:
    given = os.environ.get("FLOWNAV_ROBOT_FIXTURE")
    if given:
        return Path(given)
    if importlib.util.find_spec("torch") is None:
        pytest.fail("FLOWNAV_ROBOT_FIXTURE is not set and torch is not here to make the drive: "
                    "run `.venv/bin/python -m tests.robot.make_fixture DIR` with the main venv first")
    from .make_fixture import make_fixture

    return make_fixture(tmp_path_factory.mktemp("drive"))


def test_dry_run_of_the_export_gives_the_pytorch_commands(drive, capsys):
    if os.environ.get("FLOWNAV_ROBOT_FIXTURE"):
        assert importlib.util.find_spec("torch") is None, "the robot venv must not have torch"
    reference = json.loads((drive / "reference.json").read_text())
    args = ["dry-run", str(drive / "bag"), "--mode", "navigate", "--checkpoint", str(drive / "export"),
            "--topomap", str(drive / "map")]
    args += [a for k, v in reference["overrides"].items() for a in ("-p", f"{k}:={v}")]
    assert main(args) == 0
    rows = [line.split(",") for line in capsys.readouterr().out.strip().splitlines()[1:]]
    assert len(rows) == len(reference["commands"]) == 24
    for row, (reason, v, w) in zip(rows, reference["commands"]):
        assert row[3] == reason
        assert abs(float(row[1]) - float(v)) <= TOL and abs(float(row[2]) - float(w)) <= TOL, (row, v, w)
    assert sum(float(v) != 0.0 for _, v, _ in reference["commands"]) >= 10  # real motion compared
