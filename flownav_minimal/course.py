"""The course's executed copies: each notebook run in its full mode, outputs kept, so that a
student browsing the repository sees its figures and numbers without running anything.

    python -m flownav_minimal notebooks                      # every notebook
    python -m flownav_minimal notebooks 01 06                # the notebooks whose names start so
    python -m flownav_minimal notebooks --text-only 05       # carry edited text, run nothing

The sources in notebooks/ stay stripped (CI runs them in quick mode with nbmake); the copies
go to notebooks/executed/ under the same names. Each copy records the hash of the source cells
it was made from (metadata "flownav_minimal"), and tests/test_notebooks.py fails when a copy's
source has changed since: rerun this command for it.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import time
from pathlib import Path

from . import cli

NOTEBOOKS = Path(__file__).resolve().parents[1] / "notebooks"
EXECUTED = "executed"  # the copies' folder, inside notebooks/
META_KEY = "flownav_minimal"


class CourseError(cli.CommandError):
    """A notebook cannot be run or found; the message names it."""


def source_hash(notebook: dict) -> str:
    """sha256 of a notebook's cells as written (type and source; outputs and metadata aside):
    a copy made from these cells carries it."""
    cells = [[c["cell_type"], "".join(c["source"]) if isinstance(c["source"], list) else c["source"]]
             for c in notebook["cells"]]
    return hashlib.sha256(json.dumps(cells).encode()).hexdigest()


def stale_copies(folder: Path = NOTEBOOKS) -> list[str]:
    """The executed copies whose source notebook changed since they were made, or that have no
    source notebook any more, each as "name: why"."""
    problems = []
    for copy in sorted((folder / EXECUTED).glob("*.ipynb")):
        source = folder / copy.name
        if not source.is_file():
            problems.append(f"{copy.name}: no notebooks/{copy.name} to have been made from")
            continue
        made_from = json.loads(copy.read_text()).get("metadata", {}).get(META_KEY, {}).get("source_sha256")
        if made_from != source_hash(json.loads(source.read_text())):
            problems.append(f"{copy.name}: notebooks/{copy.name} changed since this copy was made")
    return problems


def collapse_streams(notebook) -> None:
    """Keep of each cell's printed text what a terminal shows at the end: consecutive stream
    outputs of one name (stdout, stderr) merged into one, and of every line the part after its
    last carriage return, so that a progress bar redrawn 600 times is stored as its last state
    (as a notebook front end draws it)."""
    for cell in notebook.cells:
        if cell.cell_type != "code":
            continue
        outputs = []
        for out in cell.get("outputs", []):
            if out.get("output_type") == "stream" and outputs and outputs[-1].get("output_type") == "stream" \
                    and outputs[-1].get("name") == out.get("name"):
                outputs[-1]["text"] += out["text"]
            else:
                outputs.append(out)
        for out in outputs:
            if out.get("output_type") == "stream":
                out["text"] = "\n".join(line.rstrip("\r").rsplit("\r", 1)[-1] for line in out["text"].split("\n"))
        cell["outputs"] = outputs


def execute(source: Path, target: Path, timeout: int) -> float:
    """Run `source` in its full mode (FLOWNAV_QUICK=0) in a fresh kernel started in notebooks/,
    write it with its outputs to `target`; returns the seconds it took."""
    import nbformat
    from nbclient import NotebookClient
    from nbclient.exceptions import CellExecutionError

    notebook = nbformat.read(source, as_version=4)
    made_from = source_hash(notebook)  # before the outputs: the cells as written
    previous = os.environ.get("FLOWNAV_QUICK")
    os.environ["FLOWNAV_QUICK"] = "0"  # the kernel inherits this process's environment
    start = time.perf_counter()
    try:
        NotebookClient(notebook, timeout=timeout, kernel_name="python3", record_timing=False,
                       resources={"metadata": {"path": str(source.parent)}}).execute()
    except CellExecutionError as e:
        raise CourseError(f"{source.name}: a cell failed: {cli.one_line(e)}") from None
    finally:
        if previous is None:
            os.environ.pop("FLOWNAV_QUICK", None)
        else:
            os.environ["FLOWNAV_QUICK"] = previous
    seconds = time.perf_counter() - start
    collapse_streams(notebook)
    notebook.metadata[META_KEY] = {"source_sha256": made_from, "mode": "full", "seconds": round(seconds)}
    _write(notebook, target)
    return seconds


def _write(notebook, target: Path) -> None:
    import nbformat

    target.parent.mkdir(parents=True, exist_ok=True)
    partial = target.with_name(f".{target.name}.tmp")
    nbformat.write(notebook, partial)
    partial.replace(target)  # a stopped run leaves the previous copy whole


def carry_text(source: Path, target: Path) -> int:
    """Copy the markdown and raw cells of `source` into its executed copy `target`, outputs
    kept, and mark the copy as made from the source: for edits of the text alone, which change
    nothing a cell prints. Refused, naming the cell, when a code cell differs or cells were
    added, removed or moved: then the copy must be run again. Returns the cells changed."""
    import nbformat

    if not target.is_file():
        raise CourseError(f"{source.name}: no {EXECUTED}/{source.name} to carry the text into; run it first")
    notebook, copy = nbformat.read(source, as_version=4), nbformat.read(target, as_version=4)
    again = f"run `python -m flownav_minimal notebooks {source.stem}` instead"
    if [c.cell_type for c in notebook.cells] != [c.cell_type for c in copy.cells]:
        raise CourseError(f"{source.name}: cells were added, removed or moved since {EXECUTED}/{source.name} "
                          f"was made; {again}")
    changed = 0
    for i, (cell, made) in enumerate(zip(notebook.cells, copy.cells)):
        if cell.source == made.source:
            continue
        if cell.cell_type == "code":
            raise CourseError(f"{source.name}: code cell {i} changed since {EXECUTED}/{source.name} was made; {again}")
        made.source = cell.source
        changed += 1
    copy.metadata.setdefault(META_KEY, {})["source_sha256"] = source_hash(notebook)
    _write(copy, target)
    return changed


def select(prefixes: list[str], folder: Path = NOTEBOOKS) -> list[Path]:
    """The source notebooks whose names start with one of `prefixes` (all for none)."""
    sources = sorted(folder.glob("*.ipynb"))
    if not prefixes:
        return sources
    chosen = [p for p in sources if any(p.name.startswith(prefix) for prefix in prefixes)]
    unknown = [prefix for prefix in prefixes if not any(p.name.startswith(prefix) for p in sources)]
    if unknown:
        raise CourseError(f"no notebook in {folder} starts with {', '.join(map(repr, unknown))} "
                          f"(there are {', '.join(p.stem for p in sources)})")
    return chosen


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("names", nargs="*", help="notebooks whose file names start so (default: all), e.g. 01 06")
    parser.add_argument("--timeout", type=cli.positive_int, default=3600, help="seconds per cell (default 3600)")
    parser.add_argument("--text-only", action="store_true",
                        help="carry edited markdown into the executed copies without running them "
                             "(refused where a code cell changed)")


def main(args: argparse.Namespace) -> int:
    sources = select(args.names)
    if args.text_only:
        for source in sources:
            changed = carry_text(source, NOTEBOOKS / EXECUTED / source.name)
            print(f"notebooks: {EXECUTED}/{source.name}: {changed} text cell(s) carried over", flush=True)
        return 0
    for source in sources:
        print(f"notebooks: running {source.name} in its full mode", flush=True)
        seconds = execute(source, NOTEBOOKS / EXECUTED / source.name, args.timeout)
        print(f"notebooks: {EXECUTED}/{source.name} written ({seconds:.0f} s)", flush=True)
    return 0
