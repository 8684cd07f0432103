"""Every command fails clearly: the table of wrong inputs a careless user gives, each run through
the real command line in its own process.

Each case must end with exit code 2 and one line on stderr that names the file, field or value
at fault (no traceback), and must leave no file behind in its folder (nothing a rerun would
trip over). The cases that were already handled before `cli.run` are in the table too, so that
they stay handled. The processes run a few at a time; each is cheap: the tiny preset, a 32 x 32
dataset of 6 trajectories, and inputs that are refused before any work starts.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import shutil
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import pytest
import torch
import yaml

from flownav_minimal import cli
from flownav_minimal.__main__ import main as cli_main
from flownav_minimal.model import FlowNavConfig
from flownav_minimal.train import load_run_config, save_run_config

from .conftest import write_tiny_dataset

REPO = Path(__file__).resolve().parents[1]


class Exploit:
    """Pickles as the call os.system("touch MARKER"), which a plain unpickler would run."""

    def __init__(self, marker: Path):
        self.marker = marker

    def __reduce__(self):
        return os.system, (f"touch {self.marker}",)


@dataclass
class Case:
    """One wrong command line. argv and expect are formatted with the workspace's paths
    ({data}, {run}, ...) and the case's own folder ({here}, {out} = {here}/out)."""

    id: str
    argv: list[str]
    expect: tuple[str, ...]  # substrings of the one line on stderr
    module: str = "flownav_minimal"
    setup: Callable[[Path, dict], None] | None = None  # makes files in {here} before the run
    env: dict[str, str] = field(default_factory=dict)
    traceback: bool = False  # --debug / FLOWNAV_DEBUG=1: the traceback as well


def copy_run(name: str) -> Callable[[Path, dict], None]:
    def setup(here: Path, ws: dict) -> None:
        shutil.copytree(ws["run"], here / name)
    return setup


def damaged_run(how: str) -> Callable[[Path, dict], None]:
    """A copy of the workspace's run at {here}/run with one file damaged."""

    def setup(here: Path, ws: dict) -> None:
        run = here / "run"
        shutil.copytree(ws["run"], run)
        ckpt = run / "checkpoints" / (run / "checkpoints" / "latest").read_text().strip()
        if how == "header":
            shutil.copy(ws["header"], ckpt)
        elif how == "latest":
            (run / "checkpoints" / "latest").write_bytes(b"\xff\xfe\x00step")
        elif how == "metrics":
            with (run / "metrics.jsonl").open("ab") as f:
                f.write(b"\xff\xfe not utf-8\n")
        elif how == "small header":  # config.yaml and the header say small, the tensors are tiny
            model, training = load_run_config(run / "config.yaml")
            small = FlowNavConfig.preset("small", use_depth=False, context_spacing=model.context_spacing)
            save_run_config(run / "config.yaml", small, training)
            shutil.copy(ws["small_tiny"], ckpt)
    return setup


def dataset_named_123(here: Path, ws: dict) -> None:
    shutil.copytree(ws["data"], here / "d", ignore=shutil.ignore_patterns(".flownav_cache"))
    (here / "d" / "data_config.yaml").write_text("name: 123\nmetric_waypoint_spacing: 0.25\n")


def file_at(name: str, text: str) -> Callable[[Path, dict], None]:
    def setup(here: Path, ws: dict) -> None:
        (here / name).parent.mkdir(parents=True, exist_ok=True)
        (here / name).write_text(text)
    return setup


TRAIN = ["train", "--config", "tiny", "--no-depth", "--data", "{data}", "--out", "{out}"]
SIM = ["sim-eval", "--mode", "explore", "--checkpoint", "{run}", "--json", "{out}/sim.json"]
EVAL = ["evaluate", "--checkpoint", "{run}", "--data", "{data}"]
BENCH = ["bench", "--configs", "tiny", "--no-bf16", "--no-train", "--no-sim", "--no-export"]
BAG = ["bag2dataset", "{bag}", "{out}"]
DRY = ["dry-run", "{bag}", "--checkpoint", "{run}"]
DEPLOY = "flownav_minimal.deploy"

CASES = [
    # --- train: values that are not finite -----------------------------------------------------
    Case("train-lr-inf", TRAIN + ["--lr", "inf"], ("argument --lr", "'inf'", "finite")),
    Case("train-grad-clip-nan", TRAIN + ["--grad-clip", "nan"], ("argument --grad-clip", "'nan'")),
    Case("train-yaml-lr-inf", ["train", "--config", "{here}/run.yaml", "--data", "{data}", "--out", "{out}"],
         ("{here}/run.yaml", "TrainConfig.lr=inf", "finite"),
         setup=file_at("run.yaml", "preset: tiny\nmodel: {use_depth: false}\ntraining: {lr: .inf}\n")),
    Case("train-warmup-epochs-inf", TRAIN + ["--warmup-epochs", "inf"], ("argument --warmup-epochs", "'inf'")),
    Case("train-warmup-epochs-nan", TRAIN + ["--warmup-epochs", "nan"], ("argument --warmup-epochs", "'nan'")),
    Case("train-yaml-warmup-epochs-nan", ["train", "--config", "{here}/run.yaml", "--data", "{data}", "--out", "{out}"],
         ("{here}/run.yaml", "TrainConfig.warmup_epochs=nan"),
         setup=file_at("run.yaml", "preset: tiny\ntraining: {warmup_steps: 0, warmup_epochs: .nan}\n")),
    Case("train-max-steps-0", TRAIN + ["--max-steps", "0"], ("argument --max-steps", "'0'")),
    # --- train: data, device, depth source, config files ---------------------------------------
    Case("train-data-name-123", ["train", "--config", "tiny", "--no-depth", "--data", "{here}/d", "--out", "{out}"],
         ("{here}/d/data_config.yaml", "invalid name 123"), setup=dataset_named_123),
    Case("train-missing-data", ["train", "--config", "tiny", "--data", "{here}/nothing", "--out", "{out}"],
         ("cannot start", "{here}/nothing")),
    Case("train-unsafe-pickle-in-dataset", ["train", "--config", "tiny", "--no-depth", "--data", "{evil_data}",
                                            "--out", "{out}"], ("traj_data.pkl", "posix.system")),
    Case("train-device-tpu", TRAIN + ["--device", "tpu"], ("--device 'tpu'", "cpu")),
    Case("train-device-cuda-missing", TRAIN + ["--device", "cuda"], ("--device cuda", "CUDA is not available")),
    Case("train-depth-source-pickle", ["train", "--config", "tiny", "--data", "{data}", "--out", "{out}",
                                       "--depth-source", "{evil_pth}"], ("{evil_pth}", "refused", "posix.system")),
    Case("train-depth-source-nowhere", ["train", "--config", "tiny", "--data", "{data}", "--out", "{out}",
                                        "--depth-source", "{here}/nowhere"], ("depth_source", "{here}/nowhere")),
    Case("train-preset-and-unknown-key", ["train", "--config", "{here}/run.yaml", "--data", "{data}", "--out", "{out}"],
         ("{here}/run.yaml", "'bogus'"), setup=file_at("run.yaml", "preset: tiny\nbogus: 1\n")),
    Case("train-unknown-training-key", ["train", "--config", "{here}/run.yaml", "--data", "{data}", "--out", "{out}"],
         ("{here}/run.yaml", "bacth_size"), setup=file_at("run.yaml", "preset: tiny\ntraining: {bacth_size: 4}\n")),
    Case("train-invalid-yaml", ["train", "--config", "{here}/run.yaml", "--data", "{data}", "--out", "{out}"],
         ("{here}/run.yaml", "invalid YAML"), setup=file_at("run.yaml", "model: [unclosed\n")),
    Case("train-existing-run-without-resume", ["train", "--config", "tiny", "--no-depth", "--data", "{data}",
                                               "--out", "{here}/run"], ("{here}/run", "--resume"),
         setup=copy_run("run")),
    Case("train-resume-damaged-header", ["train", "--data", "{data}", "--out", "{here}/run", "--resume"],
         ("{here}/run/checkpoints/step_0000001.safetensors", "damaged JSON"), setup=damaged_run("header")),
    Case("train-resume-latest-not-text", ["train", "--data", "{data}", "--out", "{here}/run", "--resume"],
         ("{here}/run/checkpoints/latest", "not a text file"), setup=damaged_run("latest")),
    Case("train-resume-metrics-not-utf8", ["train", "--data", "{data}", "--out", "{here}/run", "--resume"],
         ("{here}/run/metrics.jsonl", "line ", "not UTF-8"), setup=damaged_run("metrics")),
    Case("train-resume-small-header-tiny-tensors", ["train", "--data", "{data}", "--out", "{here}/run", "--resume"],
         ("{here}/run/checkpoints/step_0000001.safetensors", "does not fit"), setup=damaged_run("small header")),
    Case("train-init-small-header-tiny-tensors", TRAIN + ["--init", "{small_tiny}"],
         ("--init", "{small_tiny}", "does not fit")),
    # --- sim-eval ---------------------------------------------------------------------------
    Case("sim-eval-missing-checkpoint", ["sim-eval", "--mode", "explore", "--checkpoint", "{here}/none",
                                         "--json", "{out}/sim.json"], ("--checkpoint {here}/none", "no such file")),
    Case("sim-eval-bad-checkpoint", ["sim-eval", "--mode", "explore", "--checkpoint", "{garbage}",
                                     "--json", "{out}/sim.json"], ("{garbage}", "not a readable safetensors file")),
    Case("sim-eval-nan-checkpoint", ["sim-eval", "--mode", "explore", "--checkpoint", "{nan}",
                                     "--json", "{out}/sim.json"], ("{nan}", "inf or nan")),
    Case("sim-eval-K-abc", SIM + ["--K", "abc"], ("argument --K", "'abc'")),
    Case("sim-eval-K-0", SIM + ["--K", "0"], ("argument --K", "'0'", ">= 1")),
    Case("sim-eval-K--1", SIM + ["--K=-1"], ("argument --K", "'-1'", ">= 1")),
    Case("sim-eval-K-beyond-ddpm", ["sim-eval", "--mode", "explore", "--checkpoint", "{ddpm_run}", "--json",
                                    "{out}/sim.json", "--K", "11"], ("--K 11", "num_diffusion_iters")),
    Case("sim-eval-scene-seeds-abc", SIM + ["--scene-seeds", "abc"], ("argument --scene-seeds", "'abc'")),
    Case("sim-eval-policy-hz-0", SIM + ["--policy-hz", "0"], ("argument --policy-hz", "'0'")),
    Case("sim-eval-episodes-0", SIM + ["--episodes", "0"], ("argument --episodes", "'0'")),
    Case("sim-eval-workers-0", SIM + ["--workers", "0"], ("argument --workers", "'0'")),
    Case("reproduce-workers-0", ["reproduce", "--out", "{out}/r", "--workers", "0"], ("argument --workers", "'0'")),
    Case("reproduce-scene-seeds-abc", ["reproduce", "--out", "{out}/r", "--scene-seeds", "abc"],
         ("argument --scene-seeds", "'abc'")),
    Case("reproduce-episodes-0", ["reproduce", "--out", "{out}/r", "--episodes", "0"], ("argument --episodes", "'0'")),
    Case("reproduce-epochs-0", ["reproduce", "--out", "{out}/r", "--epochs", "0"], ("argument --epochs", "'0'")),
    Case("sim-eval-json-unwritable", ["sim-eval", "--mode", "explore", "--checkpoint", "{run}", "--json",
                                      "{here}/file.txt/sim.json"], ("--json", "{here}/file.txt is a file"),
         setup=file_at("file.txt", "a file, not a folder\n")),
    # --- collect ----------------------------------------------------------------------------
    Case("collect-missing-checkpoint", ["collect", "--checkpoint", "{here}/none", "--scene-seeds", "0",
                                        "--out", "{out}/c"], ("--checkpoint {here}/none", "no such file")),
    Case("collect-like-missing", ["collect", "--checkpoint", "{run}", "--scene-seeds", "0", "--out", "{out}/c",
                                  "--like", "{here}/nothing"], ("--like {here}/nothing", "not found")),
    Case("collect-scene-seeds-abc", ["collect", "--checkpoint", "{run}", "--scene-seeds", "abc", "--out",
                                     "{out}/c"], ("argument --scene-seeds", "'abc'")),
    Case("collect-out-is-a-file", ["collect", "--checkpoint", "{run}", "--scene-seeds", "0", "--out",
                                   "{here}/file.txt"], ("--out {here}/file.txt", "not a folder"),
         setup=file_at("file.txt", "a file, not a folder\n")),
    # --- evaluate ---------------------------------------------------------------------------
    Case("evaluate-num-samples-0", EVAL + ["--num-samples", "0"], ("argument --num-samples", "'0'")),
    Case("evaluate-num-samples--1", EVAL + ["--num-samples=-1"], ("argument --num-samples", "'-1'")),
    Case("evaluate-batch-size-0", EVAL + ["--batch-size", "0"], ("argument --batch-size", "'0'")),
    Case("evaluate-json-unwritable", EVAL + ["--json", "{here}/file.txt/eval.json"],
         ("--json", "{here}/file.txt is a file"), setup=file_at("file.txt", "a file\n")),
    Case("evaluate-figures-is-a-file", EVAL + ["--figures", "{here}/file.txt"],
         ("--figures {here}/file.txt", "not a folder"), setup=file_at("file.txt", "a file\n")),
    Case("evaluate-nan-checkpoint", ["evaluate", "--checkpoint", "{nan}"], ("{nan}", "inf or nan")),
    Case("evaluate-damaged-header", ["evaluate", "--checkpoint", "{header}"], ("{header}", "damaged JSON")),
    Case("evaluate-small-header-tiny-tensors", ["evaluate", "--checkpoint", "{small_tiny}"],
         ("{small_tiny}", "does not fit")),
    Case("evaluate-missing-checkpoint", ["evaluate", "--checkpoint", "{here}/none"], ("{here}/none", "no such file")),
    Case("evaluate-K-abc", EVAL + ["--K", "1,abc"], ("--K", "'1,abc'")),
    Case("notebooks-unknown-name", ["notebooks", "99"], ("no notebook", "'99'")),
    Case("evaluate-ddpm-spacing-on-cfm", EVAL + ["--ddpm-spacing", "trailing"], ("--ddpm-spacing", "cfm checkpoint")),
    Case("evaluate-ddpm-spacing-linspace", EVAL + ["--ddpm-spacing", "linspace"],
         ("argument --ddpm-spacing", "'linspace'")),
    # --- bench ------------------------------------------------------------------------------
    Case("bench-K-abc", BENCH + ["--K", "abc"], ("argument --K", "'abc'")),
    Case("bench-configs-bogus", ["bench", "--configs", "bogus"], ("argument --configs", "bogus")),
    Case("bench-repeats-0", BENCH + ["--repeats", "0"], ("argument --repeats", "'0'")),
    Case("bench-rounds-0", BENCH + ["--rounds", "0"], ("argument --rounds", "'0'")),
    Case("bench-json-unwritable", BENCH + ["--json", "{here}/file.txt/b.json"], ("--json", "{here}/file.txt is a file"),
         setup=file_at("file.txt", "a file\n")),
    # --- bag2dataset ------------------------------------------------------------------------
    Case("bag2dataset-rate-0", BAG + ["--rate", "0"], ("argument --rate", "'0'")),
    Case("bag2dataset-rate--4", BAG + ["--rate=-4"], ("argument --rate", "'-4'")),
    Case("bag2dataset-image-size-0", BAG + ["--image-size", "0", "0"], ("argument --image-size", "'0'")),
    Case("bag2dataset-image-size-4", BAG + ["--image-size", "4", "4"], ("image_size=(4, 4)", "--image-size")),
    Case("bag2dataset-missing-topic", BAG + ["--odom-topic", "/wheel_odom"], ("{bag}", "no topic /wheel_odom")),
    Case("bag2dataset-missing-bag", ["bag2dataset", "{here}/nobag", "{out}"], ("{here}/nobag", "bag not found")),
    # --- make-sample, train-depth-prior ---------------------------------------------------------
    Case("make-sample-no-scenes", ["make-sample", "--out", "{out}", "--train-scenes", "0", "--test-scenes", "0"],
         ("argument --train-scenes", "'0'")),
    Case("make-sample-foreign-folder", ["make-sample", "--out", "{here}", "--train-scenes", "1", "--test-scenes", "0"],
         ("{here}/gnm", "not made by make-sample"), setup=file_at("gnm/keep.txt", "not ours\n")),
    Case("train-depth-prior-without-scenes", ["train-depth-prior", "--sample", "{here}", "--steps", "1"],
         ("--sample {here}", "no scenes.json")),
    Case("train-depth-prior-near-share-over-1", ["train-depth-prior", "--sample", "{here}", "--near-share", "1.5"],
         ("--near-share 1.5", "within [0, 1]")),
    # --- export -------------------------------------------------------------------------------
    Case("export-missing-checkpoint", ["export", "--checkpoint", "{here}/none", "--out", "{out}"], ("{here}/none",)),
    Case("export-nan-checkpoint", ["export", "--checkpoint", "{nan}", "--out", "{out}"], ("{nan}", "inf or nan")),
    Case("export-upstream-pickle", ["export", "--upstream", "{evil_pth}", "--out", "{out}"], ("{evil_pth}", "refused")),
    Case("export-out-is-a-file", ["export", "--checkpoint", "{run}", "--out", "{here}/file.txt"],
         ("--out {here}/file.txt", "not a folder"), setup=file_at("file.txt", "a file\n")),
    # --- python -m flownav_minimal.deploy dry-run --------------------------------------------
    Case("dry-run-missing-checkpoint", DRY[:2] + ["--checkpoint", "{here}/none"], ("{here}/none",), DEPLOY),
    Case("dry-run-bad-checkpoint", DRY[:2] + ["--checkpoint", "{garbage}"], ("{garbage}", "safetensors"), DEPLOY),
    Case("dry-run-damaged-header", DRY[:2] + ["--checkpoint", "{header}"], ("{header}", "damaged JSON"), DEPLOY),
    Case("dry-run-nan-checkpoint", DRY[:2] + ["--checkpoint", "{nan}"], ("{nan}", "inf or nan"), DEPLOY),
    Case("dry-run-missing-bag", ["dry-run", "{here}/nobag", "--checkpoint", "{run}"], ("{here}/nobag", "not found"),
         DEPLOY),
    Case("dry-run-not-a-bag", ["dry-run", "{data}", "--checkpoint", "{run}"], ("{data}",), DEPLOY),
    Case("dry-run-missing-image-topic", DRY + ["-p", "image_topic:=/nope"], ("{bag}", "no topic /nope"), DEPLOY),
    Case("dry-run-param-not-a-float", DRY + ["-p", "max_v:=abc"], ("max_v='abc'", "float"), DEPLOY),
    Case("dry-run-param-without-value", DRY + ["-p", "max_v"], ("-p 'max_v'", "NAME:=VALUE"), DEPLOY),
    Case("dry-run-param-bad-yaml", DRY + ["-p", "max_v:=[1"], ("-p 'max_v:=[1'",), DEPLOY),
    Case("dry-run-param-unknown", DRY + ["-p", "bogus:=1"], ("unknown parameter", "bogus"), DEPLOY),
    Case("dry-run-params-file-a-list", DRY + ["--params-file", "{here}/p.yaml"], ("{here}/p.yaml", "list"), DEPLOY,
         setup=file_at("p.yaml", "- a list\n")),
    Case("dry-run-params-file-missing", DRY + ["--params-file", "{here}/none.yaml"],
         ("{here}/none.yaml", "no such file"), DEPLOY),
    # --- the traceback on demand ---------------------------------------------------------------
    Case("debug-flag-shows-the-traceback", ["--debug", "evaluate", "--checkpoint", "{here}/none"], ("{here}/none",),
         traceback=True),
    Case("debug-env-shows-the-traceback", ["evaluate", "--checkpoint", "{here}/none"], ("{here}/none",),
         env={cli.DEBUG_ENV: "1"}, traceback=True),
]
CASES_BY_ID = {case.id: case for case in CASES}
assert len(CASES_BY_ID) == len(CASES), "case ids must be unique"


def _craft_checkpoints(ws: dict) -> None:
    """Damaged copies of the run's checkpoint: not a file at all, non-finite weights, a header
    whose JSON is cut, and a header that says small over tiny tensors."""
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    src = ws["run"] / "checkpoints" / (ws["run"] / "checkpoints" / "latest").read_text().strip()
    with safe_open(str(src), "pt") as f:
        header = f.metadata()
    tensors = load_file(src)
    ws["garbage"].write_bytes(b"not a checkpoint")
    save_file({k: torch.full_like(v, float("nan")) if v.is_floating_point() and k.startswith(("model.", "ema."))
               else v for k, v in tensors.items()}, ws["nan"], metadata=header)
    save_file(tensors, ws["header"], metadata={**header, "config": header["config"][:40]})
    tiny = json.loads(header["config"])
    small = FlowNavConfig.preset("small", use_depth=False, context_spacing=tiny["context_spacing"])
    save_file(tensors, ws["small_tiny"], metadata={**header, "config": json.dumps(small.to_dict())})


@pytest.fixture(scope="module")
def ws(tmp_path_factory) -> dict:
    """The shared inputs: a dataset, a run with one checkpoint (tiny CFM without depth), a tiny
    DDPM checkpoint, damaged checkpoints, a malicious .pth and dataset, a short bag."""
    from rosbags.rosbag2 import StoragePlugin

    from .test_bags import write_bag

    root = tmp_path_factory.mktemp("cli_errors")
    ws = {"root": root, "data": write_tiny_dataset(root / "data"), "run": root / "run", "ddpm_run": root / "ddpm",
          "garbage": root / "garbage.safetensors", "nan": root / "nan.safetensors",
          "header": root / "header.safetensors", "small_tiny": root / "small_tiny.safetensors",
          "evil_pth": root / "evil.pth", "evil_data": root / "evil_data", "pwned": root / "pwned"}
    with pytest.MonkeyPatch.context() as mp:  # train.main sets MKL's reproducible mode
        mp.setenv("MKL_CBWR", os.environ.get("MKL_CBWR", "AUTO,STRICT"))
        for out, objective in ((ws["run"], "cfm"), (ws["ddpm_run"], "ddpm")):
            assert cli_main(["train", "--config", "tiny", "--no-depth", "--objective", objective, "--data",
                             str(ws["data"]), "--out", str(out), "--max-steps", "1", "--eval-every", "0"]) == 0
    _craft_checkpoints(ws)
    torch.save({"pretrained.x": Exploit(ws["pwned"])}, ws["evil_pth"])
    shutil.copytree(ws["data"], ws["evil_data"], ignore=shutil.ignore_patterns(".flownav_cache"))
    (ws["evil_data"] / "traj_0" / "traj_data.pkl").write_bytes(
        __import__("pickle").dumps({"position": Exploit(ws["pwned"]), "yaw": [0.0]}))
    ws["bag"] = write_bag(root / "bag", StoragePlugin.MCAP, compressed=True, duration_s=4.0)
    return ws


def _files(folder: Path) -> set[Path]:
    return {p for p in folder.rglob("*") if p.is_file()}


# Modules a command line imports; the fork server imports them once (torch alone takes ~2 s).
PRELOAD = ["tests.test_cli_errors", "flownav_minimal.__main__", "flownav_minimal.train", "flownav_minimal.evaluate",
           "flownav_minimal.closed_loop", "flownav_minimal.bench", "flownav_minimal.bags", "flownav_minimal.export",
           "flownav_minimal.sim.sample", "flownav_minimal.depth_prior", "flownav_minimal.reproduce",
           "flownav_minimal.deploy.__main__", "flownav_minimal.deploy.params", "flownav_minimal.deploy.replay",
           "flownav_minimal.deploy.torch_backend"]


def python_m(module: str, argv: list[str], env: dict[str, str], cwd: Path, stdout: Path, stderr: Path) -> None:
    """In a child of the fork server: what `python -m MODULE ARGV` does, in this process.

    The process gets the command's environment, folder, argv and stdout / stderr files, runs
    the module as __main__ (runpy, as the interpreter's -m does) and exits with its exit code;
    an exception that escapes is printed with its traceback and exits 1, as the interpreter
    would. Only the imports were done before, in the fork server."""
    import runpy
    import traceback

    os.environ.clear()
    os.environ.update(env)
    os.chdir(cwd)
    for fd, path in ((1, stdout), (2, stderr)):
        os.dup2(os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC), fd)
    sys.argv = [module, *argv]
    sys.modules.pop(f"{module}.__main__", None)  # -m runs the package's __main__ afresh
    code = 0
    try:
        runpy.run_module(module, run_name="__main__", alter_sys=True)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            code = e.code or 0
        else:  # sys.exit("message"), as the interpreter reports it
            print(e.code, file=sys.stderr)
            code = 1
    except BaseException:
        traceback.print_exc()
        code = 1
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


@pytest.fixture(scope="module")
def outcomes(ws) -> dict[str, tuple[subprocess.CompletedProcess, set[Path], set[Path]]]:
    """Every case's process (a few at a time), with the files of its folder before and after.

    Each case is a process of its own that runs `python -m MODULE ARGV` (`python_m`). The
    processes are forked from a server that has imported the package, so the 70 cases take
    seconds of import instead of minutes; `test_a_fresh_interpreter_agrees` runs a few cases in
    fresh interpreters as well."""
    import multiprocessing

    env = {k: v for k, v in os.environ.items() if k != cli.DEBUG_ENV}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", TQDM_DISABLE="1")
    context = multiprocessing.get_context("forkserver")
    context.set_forkserver_preload(PRELOAD)

    def run(case: Case):
        here = ws["root"] / "cases" / case.id
        here.mkdir(parents=True)
        if case.setup is not None:
            case.setup(here, ws)
        before = _files(here)
        argv = [a.format(**ws, here=here, out=here / "out") for a in case.argv]
        out, err = ws["root"] / "cases" / f"{case.id}.out", ws["root"] / "cases" / f"{case.id}.err"
        proc = context.Process(target=python_m, args=(case.module, argv, {**env, **case.env}, here, out, err))
        proc.start()
        proc.join(timeout=240)
        if proc.exitcode is None:
            proc.kill()
        result = subprocess.CompletedProcess(argv, proc.exitcode, out.read_text(), err.read_text())
        if proc.exitcode == 255:  # multiprocessing's "the fork server lost the exit status": ask a fresh interpreter
            result = subprocess.run([sys.executable, "-m", case.module, *argv], env={**env, **case.env}, cwd=here,
                                    capture_output=True, text=True, timeout=240)
            result.args = argv  # as on the forked path: test_a_fresh_interpreter_agrees replays them
        return case.id, (result, before, _files(here))

    with pytest.MonkeyPatch.context() as mp:  # the fork server starts with the commands' environment
        for key, value in env.items():
            mp.setenv(key, value)
        with concurrent.futures.ThreadPoolExecutor(max_workers=3) as pool:
            return dict(pool.map(run, CASES))


FRESH = ["train-lr-inf", "train-resume-damaged-header", "sim-eval-K-abc", "dry-run-param-bad-yaml",
         "debug-env-shows-the-traceback"]


@pytest.mark.parametrize("case_id", FRESH)
def test_a_fresh_interpreter_agrees(case_id, ws, outcomes):
    """The same command lines in fresh `python -m` processes: the same exit code and stderr."""
    case = CASES_BY_ID[case_id]
    forked = outcomes[case_id][0]
    here = ws["root"] / "cases" / case_id
    env = {k: v for k, v in os.environ.items() if k != cli.DEBUG_ENV}
    env.update(PYTHONPATH=str(REPO), OMP_NUM_THREADS="1", TQDM_DISABLE="1", **case.env)
    fresh = subprocess.run([sys.executable, "-m", case.module, *forked.args], env=env, cwd=here,
                           capture_output=True, text=True, timeout=240, check=False)
    assert fresh.returncode == forked.returncode == 2
    if case.traceback:
        assert fresh.stderr.splitlines()[-1] == forked.stderr.splitlines()[-1]
    else:
        assert fresh.stderr == forked.stderr


@pytest.mark.parametrize("case_id", list(CASES_BY_ID))
def test_a_wrong_input_is_one_line_and_exit_code_2(case_id, ws, outcomes):
    case = CASES_BY_ID[case_id]
    if case_id == "train-device-cuda-missing" and torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    proc, before, after = outcomes[case_id]
    here = ws["root"] / "cases" / case_id
    assert proc.returncode == 2, proc.stderr[-3000:]
    assert ("Traceback" in proc.stderr) == case.traceback, proc.stderr[-3000:]
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    message = lines[-1]
    if not case.traceback:
        assert len(lines) == 1, proc.stderr
    for want in case.expect:
        want = want.format(**ws, here=here, out=here / "out")
        assert want in message, f"{want!r} not in {message!r}"
    assert after == before, f"left behind: {sorted(map(str, after - before))}"
    assert not ws["pwned"].exists(), "a pickle ran its code"


def test_an_unexpected_error_keeps_its_traceback_and_ctrl_c_is_one_line(capsys):
    """cli.run reports what a user can fix; a bug (any other exception) propagates as it is."""

    def bug():
        raise ZeroDivisionError("a bug")

    def interrupted():
        raise KeyboardInterrupt

    def refused():
        raise cli.CommandError("--x 3: must be\nbelow 2")

    with pytest.raises(ZeroDivisionError):
        cli.run("cmd", bug)
    assert cli.run("cmd", interrupted) == 130
    assert capsys.readouterr().err == "cmd: interrupted\n"
    assert cli.run("cmd", refused) == 2
    assert capsys.readouterr().err == "cmd: --x 3: must be; below 2\n"
    assert cli.run("cmd", lambda: None) == 0


def test_output_checks_leave_nothing_and_name_the_path(tmp_path):
    target = tmp_path / "new" / "deeper" / "out.json"
    cli.check_output_file(target, "--json")
    assert not target.exists()  # the parents are made, the probe is removed
    (tmp_path / "kept.json").write_text("old")
    cli.check_output_file(tmp_path / "kept.json", "--json")
    assert (tmp_path / "kept.json").read_text() == "old"
    with pytest.raises(cli.CommandError, match="is a folder"):
        cli.check_output_file(tmp_path, "--json")
    cli.check_output_folder(tmp_path / "figures", "--figures")
    assert (tmp_path / "figures").is_dir() and not list((tmp_path / "figures").iterdir())


@pytest.mark.parametrize("text, parse, ok", [
    ("1,2,5", cli.positive_ints, [1, 2, 5]), ("0", cli.positive_ints, None), ("a", cli.positive_ints, None),
    ("3", cli.positive_int, 3), ("-1", cli.nonnegative_int, None), ("inf", cli.finite_float, None),
    ("nan", cli.positive_float, None), ("0", cli.positive_float, None), ("0", cli.nonnegative_float, 0.0),
    ("500,501", cli.int_list(0), [500, 501]), ("tiny,small", cli.choices_list(("tiny", "small")), ["tiny", "small"]),
    ("huge", cli.choices_list(("tiny",)), None),
    ("4500-4503,4510", cli.int_list(0, ranges=True), [4500, 4501, 4502, 4503, 4510]),
    ("7-7", cli.int_list(0, ranges=True), [7]), ("9-3", cli.int_list(0, ranges=True), None),
    ("1-x", cli.int_list(0, ranges=True), None), ("4500-4503", cli.int_list(0), None),
])
def test_argument_types(text, parse, ok):
    import argparse

    if ok is None:
        with pytest.raises(argparse.ArgumentTypeError):
            parse(text)
    else:
        assert parse(text) == ok


def test_a_dataset_config_without_a_name_trains_under_the_folders_name(ws, tmp_path):
    data = tmp_path / "hallway"
    shutil.copytree(ws["data"], data, ignore=shutil.ignore_patterns(".flownav_cache", "splits"))
    config = yaml.safe_load((data / "data_config.yaml").read_text())
    (data / "data_config.yaml").write_text(yaml.safe_dump({k: v for k, v in config.items() if k != "name"}))
    from flownav_minimal.data import load_data_config

    assert {spec.name for spec in load_data_config(data)["train"]} == {"hallway"}
