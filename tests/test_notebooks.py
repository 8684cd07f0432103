"""The notebooks as files: outputs stripped, a stated goal, a parameters cell with the quick mode.

Running them is nbmake's job (`pytest` collects notebooks/*.ipynb with --nbmake).
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS, "no notebooks found"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.name for p in NOTEBOOKS])
def test_notebook_is_stripped_and_well_formed(path):
    nb = json.loads(path.read_text())
    cells = nb["cells"]
    for i, cell in enumerate(cells):
        if cell["cell_type"] == "code":
            assert cell.get("outputs") == [], f"{path.name} cell {i} has outputs: strip them"
            assert cell.get("execution_count") is None, f"{path.name} cell {i} has an execution count"
    first = cells[0]
    assert first["cell_type"] == "markdown" and "What you will learn" in "".join(first["source"])
    assert "Run time" in "".join(first["source"]), f"{path.name}: state the run time in the first cell"
    params = [c for c in cells if "parameters" in c.get("metadata", {}).get("tags", [])]
    assert len(params) == 1 and "FLOWNAV_QUICK" in "".join(params[0]["source"]), \
        f"{path.name}: one parameters-tagged cell must read FLOWNAV_QUICK"
    code = [c for c in cells if c["cell_type"] == "code"]
    prose = [c for c in cells if c["cell_type"] == "markdown"]
    assert len(prose) >= len(code) / 2, f"{path.name}: mostly prose, please"
    longest = max(len("".join(c["source"]).splitlines()) for c in code)
    assert longest <= 40, f"{path.name}: a code cell of {longest} lines; keep cells short"


def test_notebooks_folder_tracks_no_generated_files():
    """Figures the notebooks draw go to outputs/notebooks/ (git-ignored), never beside them."""
    import shutil
    import subprocess

    folder = NOTEBOOKS[0].parent
    if shutil.which("git") is None or not (folder.parent / ".git").exists():
        pytest.skip("not a git checkout")
    tracked = subprocess.run(["git", "ls-files", "notebooks"], cwd=folder.parent, capture_output=True,
                             text=True, check=True).stdout.split()
    generated = [f for f in tracked if Path(f).suffix not in (".ipynb", ".md", ".py")]
    assert not generated, f"generated files tracked in notebooks/: {generated}"


def test_executed_copies_were_made_from_the_current_sources():
    """notebooks/executed/ holds full-mode copies for browsing (`python -m flownav_minimal
    notebooks NAME` makes them); a copy whose source changed since is out of date."""
    from flownav_minimal import course

    stale = course.stale_copies()
    assert not stale, "; ".join(stale) + ": rerun `python -m flownav_minimal notebooks <name>`"
    for copy in sorted((NOTEBOOKS[0].parent / course.EXECUTED).glob("*.ipynb")):
        nb = json.loads(copy.read_text())
        assert nb["metadata"][course.META_KEY]["mode"] == "full"
        assert any(c.get("outputs") for c in nb["cells"] if c["cell_type"] == "code"), f"{copy.name}: no outputs"
        redrawn = [i for i, c in enumerate(nb["cells"]) for o in c.get("outputs", [])
                   if o["output_type"] == "stream" and "\r" in "".join(o["text"])]
        assert not redrawn, f"{copy.name}: cells {redrawn} keep every redraw of a progress bar"


def test_collapse_streams_keeps_what_a_terminal_shows():
    import nbformat

    from flownav_minimal import course

    def stream(name, text):
        return nbformat.v4.new_output("stream", name=name, text=text)

    cell = nbformat.v4.new_code_cell("train()")
    cell.outputs = [stream("stderr", "run dir /tmp/x\n"), stream("stderr", "\r  0%| 0/3"),
                    stream("stderr", "\r 33%| 1/3"), stream("stderr", "\r100%| 3/3\r"), stream("stderr", "\ndone\n"),
                    stream("stdout", "ready\n"), stream("stderr", "\rtail")]
    notebook = nbformat.v4.new_notebook(cells=[cell, nbformat.v4.new_markdown_cell("text\r")])
    course.collapse_streams(notebook)
    assert [(o.name, o.text) for o in cell.outputs] == [("stderr", "run dir /tmp/x\n100%| 3/3\ndone\n"),
                                                        ("stdout", "ready\n"), ("stderr", "tail")]
    assert notebook.cells[1].source == "text\r"  # markdown is left as written


def test_a_copy_is_stale_once_its_source_changes(tmp_path):
    from flownav_minimal import course

    source = {"cells": [{"cell_type": "code", "source": ["x = 1\n", "x"], "outputs": [], "metadata": {}}],
              "metadata": {}}
    (tmp_path / course.EXECUTED).mkdir()
    (tmp_path / "01_a.ipynb").write_text(json.dumps(source))
    copy = {**source, "metadata": {course.META_KEY: {"source_sha256": course.source_hash(source), "mode": "full"}}}
    copy["cells"] = [{**source["cells"][0], "source": "x = 1\nx", "outputs": [{"output_type": "execute_result"}]}]
    (tmp_path / course.EXECUTED / "01_a.ipynb").write_text(json.dumps(copy))
    assert course.stale_copies(tmp_path) == []  # outputs and the source's list form do not count
    source["cells"][0]["source"] = ["x = 2\n", "x"]
    (tmp_path / "01_a.ipynb").write_text(json.dumps(source))
    assert course.stale_copies(tmp_path) == ["01_a.ipynb: notebooks/01_a.ipynb changed since this copy was made"]
    (tmp_path / "01_a.ipynb").unlink()
    assert course.stale_copies(tmp_path) == ["01_a.ipynb: no notebooks/01_a.ipynb to have been made from"]
    with pytest.raises(course.CourseError, match="starts with '02'"):
        course.select(["02"], tmp_path)


def test_carry_text_moves_edited_markdown_into_the_copy_and_refuses_code_changes(tmp_path):
    import nbformat

    from flownav_minimal import course

    source = nbformat.v4.new_notebook(cells=[nbformat.v4.new_markdown_cell("K = 2 is best"),
                                             nbformat.v4.new_code_cell("print(2)")])
    copy = nbformat.from_dict(json.loads(nbformat.writes(source)))
    copy.cells[1].outputs = [nbformat.v4.new_output("stream", name="stdout", text="2\n")]
    copy.metadata[course.META_KEY] = {"source_sha256": course.source_hash(source), "mode": "full"}
    (tmp_path / course.EXECUTED).mkdir()
    nbformat.write(copy, tmp_path / course.EXECUTED / "01_a.ipynb")
    source.cells[0].source = "K = 2 prints 2"
    nbformat.write(source, tmp_path / "01_a.ipynb")
    assert course.stale_copies(tmp_path) == ["01_a.ipynb: notebooks/01_a.ipynb changed since this copy was made"]
    assert course.carry_text(tmp_path / "01_a.ipynb", tmp_path / course.EXECUTED / "01_a.ipynb") == 1
    assert course.stale_copies(tmp_path) == []
    carried = nbformat.read(tmp_path / course.EXECUTED / "01_a.ipynb", as_version=4)
    assert carried.cells[0].source == "K = 2 prints 2" and carried.cells[1].outputs[0].text == "2\n"
    assert carried.metadata[course.META_KEY]["mode"] == "full"
    source.cells[1].source = "print(3)"
    nbformat.write(source, tmp_path / "01_a.ipynb")
    with pytest.raises(course.CourseError, match="01_a.ipynb: code cell 1 changed"):
        course.carry_text(tmp_path / "01_a.ipynb", tmp_path / course.EXECUTED / "01_a.ipynb")
    source.cells.append(nbformat.v4.new_markdown_cell("more"))
    nbformat.write(source, tmp_path / "01_a.ipynb")
    with pytest.raises(course.CourseError, match="cells were added, removed or moved"):
        course.carry_text(tmp_path / "01_a.ipynb", tmp_path / course.EXECUTED / "01_a.ipynb")
