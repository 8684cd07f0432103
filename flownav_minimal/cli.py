"""What every command shares: the error a user can fix, argument types, output-path checks, and
the one place where an error becomes a line on stderr and an exit code.

    CommandError          a bad argument, input file or output path; its message is one line
                          that names the file, field or value at fault
      Interrupted         SIGINT / SIGTERM stopped a command after it saved its work
    run(command, fn)      call fn(); a CommandError prints "COMMAND: message" and returns 2
                          (Interrupted: 128 + the signal); Ctrl-C elsewhere prints
                          "COMMAND: interrupted" and returns 130

Every command checks its arguments and output paths before it starts work, so that a typo
costs seconds, not the run. Only CommandError (and the package's errors derived from it:
TrainError, RunError, DatasetError, BagError, EvaluateError) is reported this way: any other
exception is a bug and keeps its traceback. `--debug`, or FLOWNAV_DEBUG=1 in the environment,
shows the traceback of a CommandError too.

No torch here: the robot's torch-free runtime (`python -m flownav_minimal.deploy`) uses it.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import sys
import traceback
from pathlib import Path
from typing import Callable

DEBUG_ENV = "FLOWNAV_DEBUG"  # FLOWNAV_DEBUG=1: tracebacks for CommandError as well
MAX_MESSAGE = 600  # characters of an error line; --debug prints all of it


class CommandError(Exception):
    """A command cannot do what it was asked. The message is one line naming what is wrong."""

    exit_code = 2


class Interrupted(CommandError):
    """A signal stopped the command after it saved its work; the exit code is 128 + signal, as
    a shell reports a process the signal ended."""

    def __init__(self, message: str, signum: int):
        super().__init__(message)
        self.exit_code = 128 + signum


def debug_requested() -> bool:
    return os.environ.get(DEBUG_ENV, "") not in ("", "0")


def one_line(error: BaseException) -> str:
    """The message on one line: the lines of a multi-line message joined with '; '."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return "; ".join(lines) or type(error).__name__


def checkpoint_problem(error: BaseException) -> str:
    """What a checkpoint reader's exception says, in words: a header whose JSON is damaged
    (json.JSONDecodeError) or lacks a key (KeyError) gives a message that names neither."""
    if isinstance(error, json.JSONDecodeError):
        return f"its header holds damaged JSON ({error.msg} at character {error.pos})"
    if isinstance(error, KeyError):
        return f"its header lacks the entry {error}"
    return one_line(error)


def unpickling_refusal(path: object, error: BaseException) -> str:
    """One line for a file that torch.load(weights_only=True) refused: it holds Python objects
    (code a pickle would run), not only tensors. torch's message is many lines of advice; the
    reason is one phrase of it."""
    text = str(error)
    named = re.search(r"GLOBAL ([\w.]+)", text)  # the callable the pickle would have run
    operand = re.search(r"Unsupported operand \d+", text)  # not a pickle at all
    reason = (f"it calls {named.group(1)}" if named else operand.group(0) if operand
              else next(iter(text.splitlines()), type(error).__name__))
    return (f"{path}: refused: not a file of plain tensors, and torch.load(weights_only=True) does "
            f"not run the code a pickle holds ({reason})")


def run(command: str, fn: Callable[[], int | None], debug: bool = False) -> int:
    """fn()'s exit code (None: 0); a CommandError or Ctrl-C becomes one line on stderr.

    Under torchrun only rank 0 prints (every rank raises the same error)."""
    debug = debug or debug_requested()
    quiet = os.environ.get("RANK", "0") != "0"
    try:
        return int(fn() or 0)
    except CommandError as e:
        if debug:
            traceback.print_exc()
        if not quiet:
            message = one_line(e)
            if len(message) > MAX_MESSAGE and not debug:  # e.g. every key of a checkpoint that does not fit
                message = message[:MAX_MESSAGE] + f" ... (the rest with --debug or {DEBUG_ENV}=1)"
            print(f"{command}: {message}", file=sys.stderr)
        return e.exit_code
    except KeyboardInterrupt:
        if debug:
            traceback.print_exc()
        if not quiet:
            print(f"{command}: interrupted", file=sys.stderr)
        return 130


class ArgumentParser(argparse.ArgumentParser):
    """argparse with its errors on one line: "PROG: error: MESSAGE (see PROG --help)", exit 2."""

    def error(self, message: str):  # type: ignore[override]
        print(f"{self.prog}: error: {message} (see {self.prog} --help)", file=sys.stderr)
        sys.exit(2)


# ---------------------------------------------------------------------------------------------
# Argument types: argparse reports a bad value as "argument --X: MESSAGE"
# ---------------------------------------------------------------------------------------------


def _number(text: str, kind: type) -> float:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not {'an integer' if kind is int else 'a number'}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r}: must be a finite number")
    return value


def positive_int(text: str) -> int:
    value = _number(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 1")
    return int(value)


def nonnegative_int(text: str) -> int:
    value = _number(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be an integer >= 0")
    return int(value)


def finite_float(text: str) -> float:
    return float(_number(text, float))


def positive_float(text: str) -> float:
    value = _number(text, float)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number > 0")
    return float(value)


def nonnegative_float(text: str) -> float:
    value = _number(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r}: must be a number >= 0")
    return float(value)


def int_list(minimum: int, ranges: bool = False) -> Callable[[str], list[int]]:
    """A type for comma-separated integers >= minimum, e.g. --K 1,2,5,10 (order kept). With
    `ranges`, an item A-B stands for A, A+1, ..., B (inclusive, as the reports print scene
    spans), e.g. --scene-seeds 500-507,1500-1507."""

    def parse(text: str) -> list[int]:
        parts = [v.strip() for v in text.split(",") if v.strip()]
        if not parts:
            example = "500-507,1500" if ranges else "1,2,5"
            raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers such as {example}")
        values = []
        where = f"{text!r}: " if len(parts) > 1 else ""
        for part in parts:
            first, dash, last = part.partition("-")
            try:
                span = [int(first), int(last)] if ranges and dash and first else [int(part)]
            except ValueError:
                kind = "an integer or a range A-B" if ranges else "an integer"
                raise argparse.ArgumentTypeError(f"{where}{part!r} is not {kind}") from None
            if min(span) < minimum:
                raise argparse.ArgumentTypeError(f"{where}{part!r}: must be an integer >= {minimum}")
            if span[-1] < span[0]:
                raise argparse.ArgumentTypeError(f"{where}{part!r}: a range A-B needs A <= B")
            values.extend(range(span[0], span[-1] + 1))
        return values

    return parse


positive_ints = int_list(1)


def choices_list(allowed: tuple[str, ...]) -> Callable[[str], list[str]]:
    """A type for comma-separated names out of `allowed`, e.g. --configs paper,small."""

    def parse(text: str) -> list[str]:
        names = [v.strip() for v in text.split(",") if v.strip()]
        unknown = [n for n in names if n not in allowed]
        if not names or unknown:
            raise argparse.ArgumentTypeError(f"{text!r}: choose from {', '.join(allowed)}"
                                             + (f" (unknown {', '.join(unknown)})" if unknown else ""))
        return names

    return parse


# ---------------------------------------------------------------------------------------------
# Output paths, checked before the work
# ---------------------------------------------------------------------------------------------


def check_output_file(path: Path | None, option: str) -> None:
    """Raise CommandError unless a file can be written at `path` (None: nothing to check).

    Creates the missing parent folders (what the command would do anyway) and tries a write:
    a file it creates for the test is removed, an existing file is opened for appending only,
    so nothing it leaves behind changes a rerun."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise CommandError(f"{option} {path}: is a folder; give a file name")
    _check_parents(path, option)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        existed = path.exists()
        with path.open("a"):
            pass
        if not existed:
            path.unlink()
    except OSError as e:
        raise CommandError(f"{option} {path}: cannot be written ({e.strerror or e})") from None


def check_output_folder(path: Path | None, option: str) -> None:
    """Raise CommandError unless `path` is, or can be made, a folder to write files into."""
    if path is None:
        return
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise CommandError(f"{option} {path}: exists and is not a folder")
    _check_parents(path, option)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write_test_{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as e:
        raise CommandError(f"{option} {path}: cannot be written ({e.strerror or e})") from None


def _check_parents(path: Path, option: str) -> None:
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise CommandError(f"{option} {path}: {parent} is a file, not a folder")
            return
