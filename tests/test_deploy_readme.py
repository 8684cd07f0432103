"""The deploy README's quick start, command by command: every line of its code blocks is
recognised and checked here, against the package (parameters, launch arguments, topics, the
twist_mux file, the robot's install list) or by running it (the export's arguments, the dry
run and bench on an export and a bag at the paths the README names). A new command in the
quick start fails this test until it is checked too."""

from __future__ import annotations

import dataclasses
import re
import shlex
import sys
from pathlib import Path

import pytest
import yaml

import flownav_minimal.deploy as deploy
from flownav_minimal.deploy import LAUNCH_FILE, TWIST_MUX_FILE, DeployParams
from flownav_minimal.export import add_arguments, export_model

from .conftest import build_model
from .robot.fakes import frames, write_camera_bag

README = Path(deploy.__file__).parent / "README.md"
NS = "/robot1"

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - the main venv is 3.11
    import tomli as tomllib


def quick_start_commands() -> list[list[str]]:
    text = README.read_text()
    section = text[text.index("## Quick start"):text.index("### On the Raspberry Pi 4")]
    blocks = re.findall(r"```bash\n(.*?)```", section, flags=re.S)
    commands = []
    for block in blocks:
        for line in block.splitlines():
            line = line.split(" # ")[0].strip()
            if not line:
                continue
            command: list[str] = []
            for word in shlex.split(line):  # `a; b` is two commands
                command.append(word.rstrip(";"))
                if word.endswith(";"):
                    commands.append(command)
                    command = []
            commands.append(command)
    return commands


def launch_arguments() -> set[str]:
    return set(re.findall(r'DeclareLaunchArgument\("(\w+)"', LAUNCH_FILE.read_text()))


def check_launch(words: list[str], home: Path) -> None:
    assert words[2] == "$FLOWNAV_DEPLOY/launch/flownav.launch.py"
    args = dict(w.split(":=", 1) for w in words[3:])
    assert set(args) <= launch_arguments(), args
    assert args.get("namespace") == NS.strip("/")
    values = {k: v.replace("$HOME", str(home)) for k, v in args.items() if k in ("checkpoint", "topomap")}
    DeployParams(**values)
    import importlib.util

    spec = importlib.util.spec_from_file_location("flownav_launch", LAUNCH_FILE)
    launch = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(launch)
    cmd = launch.node_command(args["mode"], "p.yaml", "python", namespace=args["namespace"], **values)
    assert ["-r", f"__ns:={NS}"] == cmd[cmd.index("__ns:=" + NS) - 1: cmd.index("__ns:=" + NS) + 1]


@pytest.fixture(scope="module")
def home(tmp_path_factory) -> Path:
    """A home folder with what the quick start's commands read: ~/flownav-models/small (an
    export of the tiny model) and drive1 (a camera + odometry-less bag under /robot1)."""
    home = tmp_path_factory.mktemp("home")
    export_model(build_model("tiny", objective="cfm", use_depth=True), home / "flownav-models" / "small", "onnx")
    write_camera_bag(home / "drive1", frames(8, seed=2, size=(60, 80)), [0.25 * k for k in range(8)],
                     f"{NS}/oakd/rgb/preview/image_raw")
    return home


def test_every_quick_start_command_is_checked(home, monkeypatch, capsys):
    import argparse

    from flownav_minimal.deploy.__main__ import main as deploy_main

    monkeypatch.chdir(home)
    defaults = DeployParams()
    pyproject = tomllib.loads((Path(__file__).parents[1] / "pyproject.toml").read_text())
    robot_list = pyproject["tool"]["flownav-minimal"]["robot"]
    seen = set()
    for words in quick_start_commands():
        line = " ".join(words)
        head = words[:2]
        if words[0] == "source" or words[:2] == ["ros2", "daemon"] or words[0] == "git":
            kind = "shell"
        elif words[:3] == ["sudo", "apt", "install"]:
            assert set(words[3:]) == {"ros-humble-twist-mux", "ros-humble-irobot-create-msgs", "python3-venv"}
            kind = "apt"
        elif words[:4] == ["python3", "-m", "venv", "--system-site-packages"]:
            kind = "venv"
        elif words[:2] == ["pip", "install"] and words[2] == "--no-deps":
            assert words[3:] == ["-e", "~/flownav-minimal"]
            kind = "pip-package"
        elif words[:2] == ["pip", "install"]:
            assert words[2:] == robot_list, "the README's robot install must be pyproject's robot list"
            kind = "pip-robot"
        elif words[0] in ("python", "export") and "import" in line and "flownav_minimal.deploy" in line:
            if "FLOWNAV_DEPLOY" in line:  # the folder the later commands take launch/ and config/ from
                assert deploy.PARAMS_FILE.parents[1] / "launch" / "flownav.launch.py" == LAUNCH_FILE
            kind = "check-import"
        elif words[0] == "export" and words[1].startswith("ROS_"):
            assert words[1].split("=")[0] in ("ROS_DISCOVERY_SERVER", "ROS_SUPER_CLIENT")
            kind = "discovery"
        elif words[:3] == ["ros2", "topic", "list"] or words[0] == "grep":
            assert words[-1] == f"{NS}/oakd" if words[0] == "grep" else True
            kind = "topic-list"
        elif words[:4] == ["python", "-m", "flownav_minimal", "export"]:
            parser = argparse.ArgumentParser()
            add_arguments(parser)
            args = parser.parse_args(words[4:])
            assert (args.checkpoint is None) != (args.upstream is None)
            kind = "export"
        elif words[0] == "scp":
            kind = "copy"
        elif words[:3] == ["ros2", "bag", "record"]:
            assert words[3:5] == [f"{NS}/{defaults.image_topic}", f"{NS}/{defaults.odom_topic}"]
            kind = "bag"
        elif words[:4] == ["python", "-m", "flownav_minimal.deploy", "dry-run"]:
            args = [w.replace("~", str(home)) for w in words[4:]]
            assert deploy_main(["dry-run", *args, "-p", "threads:=1"]) == 0
            rows = capsys.readouterr().out.strip().splitlines()
            assert rows[0] == "time_s,v,w,reason,closest_node,reached,published" and len(rows) == 9
            assert rows[-1].split(",")[3] == "ok"
            kind = "dry-run"
        elif words[:4] == ["python", "-m", "flownav_minimal.deploy", "bench"]:
            args = [w.replace("~", str(home)) for w in words[4:]]
            assert deploy_main(["bench", *args, "--repeats", "1"]) == 0
            assert len(capsys.readouterr().out.strip().splitlines()) == len(args) - 2  # one per thread count
            kind = "bench"
        elif head == ["ros2", "run"] and words[2:4] == ["twist_mux", "twist_mux"]:
            assert words[words.index("--params-file") + 1] == "$FLOWNAV_DEPLOY/config/twist_mux.yaml"
            assert TWIST_MUX_FILE == Path(deploy.PARAMS_FILE).parent / "twist_mux.yaml"
            assert ["-r", f"__ns:={NS}"] == words[5:7] and words[-2:] == ["-r", "cmd_vel_out:=cmd_vel"]
            kind = "twist_mux"
        elif head == ["ros2", "run"] and words[2] == "teleop_twist_keyboard":
            assert words[-2:] == ["-r", f"cmd_vel:={defaults.teleop_topic}"]
            kind = "teleop"
        elif head == ["ros2", "launch"]:
            check_launch(words, home)
            kind = "launch-" + dict(w.split(":=", 1) for w in words[3:])["mode"]
        elif words[:3] == ["ros2", "action", "send_goal"]:
            assert words[3:5] == [f"{NS}/undock", "irobot_create_msgs/action/Undock"]
            kind = "undock"
        elif words[:3] == ["ros2", "topic", "pub"]:
            rate = float(words[words.index("-r") + 1])
            assert rate >= 2 / defaults.enable_timeout_s  # at least two messages per timeout
            assert words[-3:] == [f"{NS}/{defaults.enable_topic}", "std_msgs/msg/Bool", "{data: true}"]
            kind = "enable"
        elif words[:3] == ["ros2", "topic", "echo"]:
            assert words[3] == f"{NS}/navigate/status"
            kind = "status"
        elif words[:3] == ["ros2", "service", "call"]:
            assert words[3:] == [f"{NS}/{defaults.clear_service}", "std_srvs/srv/Trigger"]
            kind = "clear"
        else:
            raise AssertionError(f"the quick start has a command no test checks: {line}")
        seen.add(kind)
    assert {"pip-robot", "export", "dry-run", "bench", "twist_mux", "launch-create_topomap", "launch-navigate",
            "undock", "enable", "clear", "discovery"} <= seen


def test_the_twist_mux_file_names_this_nodes_topics():
    mux = yaml.safe_load(TWIST_MUX_FILE.read_text())["twist_mux"]["ros__parameters"]["topics"]
    names = {entry["topic"] for entry in mux.values()}
    assert names == {DeployParams().cmd_vel_topic, DeployParams().teleop_topic}
    assert {f.name for f in dataclasses.fields(DeployParams)} >= {"cmd_vel_topic", "teleop_topic"}
