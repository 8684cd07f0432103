"""The package's modules import each other without a cycle: every import counts, the ones
inside functions too, since a lazy import hides a dependency but does not remove it. The
robot's deploy package reaches neither the training nor the evaluation code."""

from __future__ import annotations

import ast
import os
import subprocess
import sys
import textwrap
from pathlib import Path

from flownav_minimal.runs import checkpoint_path, write_latest
from flownav_minimal.weights import save_checkpoint

from .conftest import build_model

PACKAGE = Path(__file__).resolve().parents[1] / "flownav_minimal"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_module(name: str) -> bool:
    path = PACKAGE.parent.joinpath(*name.split("."))
    return path.with_suffix(".py").is_file() or (path / "__init__.py").is_file()


def import_graph() -> dict[str, set[str]]:
    """module -> the package modules it imports anywhere in its file (TYPE_CHECKING included)."""
    graph: dict[str, set[str]] = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        name = _module_name(path)
        package = name.split(".") if path.name == "__init__.py" else name.split(".")[:-1]
        targets = graph.setdefault(name, set())
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                targets |= {a.name for a in node.names if a.name.startswith("flownav_minimal")}
            elif isinstance(node, ast.ImportFrom):
                base = ".".join(package[: len(package) - node.level + 1] + [node.module or ""]).strip(".") \
                    if node.level else (node.module or "")
                if base.startswith("flownav_minimal"):
                    # `from . import cli` names a module; `from .model import FlowNav` a name in one
                    targets |= {f"{base}.{a.name}" if _is_module(f"{base}.{a.name}") else base for a in node.names}
        targets.discard(name)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle as [a, b, ..., a], or None (depth-first search)."""
    state: dict[str, int] = {}  # 1 = on the current path, 2 = done
    path: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        path.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        path.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            return cycle
    return None


def test_find_cycle_known_answers():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_the_graph_sees_relative_and_lazy_imports():
    graph = import_graph()
    assert "flownav_minimal.model" in graph["flownav_minimal.train"]  # from .model import ...
    assert "flownav_minimal.cli" in graph["flownav_minimal.bench"]  # from . import cli
    assert "flownav_minimal.sim" in graph["flownav_minimal.bench"]  # inside a function


def test_no_import_cycle():
    assert find_cycle(import_graph()) is None


# model.py is the model only: it imports nothing from the package and reads or writes no file
# (the formats are weights.py's).
FORMAT_MODULES = ("json", "pickle", "safetensors", "tempfile", "yaml")  # importing one means a format
FILE_CALLS = {"open", "torch.load", "torch.save", "json.load", "json.loads", "json.dump", "json.dumps",
              "yaml.load", "yaml.safe_load", "yaml.dump", "yaml.safe_dump"}
FILE_METHODS = {"read_text", "write_text", "read_bytes", "write_bytes", "from_pretrained", "save_pretrained",
                "safe_open", "save_file"}  # by their last name: x.read_text(), Cls.from_pretrained(...)


def _dotted(node: ast.expr) -> str:
    """`torch.load` for the call target torch.load, `open` for open, `write_text` for
    Path(p).write_text (the attribute alone where its base is not a name); '' otherwise."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        base = _dotted(node.value)
        return f"{base}.{node.attr}" if base else node.attr
    return ""


def package_imports_and_file_io(source: str) -> list[str]:
    """Every package import, format-module import and file-reading or -writing call in a
    module's source, anywhere in it (inside functions too), as 'line N: what', in line order."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            module = node.module or ""
            if node.level > 0 or module.startswith("flownav_minimal"):
                found.append((node.lineno, f"from {'.' * node.level}{module} import ..."))
            elif module.split(".")[0] in FORMAT_MODULES:
                found.append((node.lineno, f"from {module} import ..."))
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.startswith("flownav_minimal") or alias.name.split(".")[0] in FORMAT_MODULES:
                    found.append((node.lineno, f"import {alias.name}"))
        elif isinstance(node, ast.Call):
            name = _dotted(node.func)
            if name in FILE_CALLS or name.rsplit(".", 1)[-1] in FILE_METHODS:
                found.append((node.lineno, f"{name}(...)"))
    return [f"line {line}: {what}" for line, what in sorted(found)]


def test_the_file_io_check_known_answers():
    source = ("import math\nimport yaml\nfrom . import data\nfrom flownav_minimal.data import x\n"
              "def f(p):\n    from safetensors import safe_open\n    open(p)\n    torch.load(p)\n"
              "    Path(p).write_text('')\n    Model.from_pretrained(p)\n    return math.sqrt(2)\n")
    assert package_imports_and_file_io(source) == [
        "line 2: import yaml", "line 3: from . import ...", "line 4: from flownav_minimal.data import ...",
        "line 6: from safetensors import ...", "line 7: open(...)", "line 8: torch.load(...)",
        "line 9: write_text(...)", "line 10: Model.from_pretrained(...)"]
    assert package_imports_and_file_io("import torch\nx = torch.zeros(3).sum()\n") == []


def test_model_imports_nothing_from_the_package_and_reads_no_file():
    found = package_imports_and_file_io((PACKAGE / "model.py").read_text(encoding="utf-8"))
    assert found == [], f"model.py must hold the model only (file formats go to weights.py): {found}"


def test_weights_imports_the_model_and_the_model_not_weights():
    graph = import_graph()
    assert "flownav_minimal.model" in graph["flownav_minimal.weights"]
    assert graph["flownav_minimal.model"] == set()


# The robot's computer runs flownav_minimal.deploy: it must not load the training or the
# evaluation code (nor their dependencies), however it gets there.
NOT_ON_THE_ROBOT = ("flownav_minimal.train", "flownav_minimal.evaluate")
DEPLOY_MODULES = sorted(_module_name(path) for path in (PACKAGE / "deploy").glob("*.py"))


def import_chain(graph: dict[str, set[str]], start: str, target: str) -> list[str] | None:
    """The shortest chain of imports [start, ..., target], or None (breadth-first search)."""
    parent: dict[str, str | None] = {start: None}
    queue = [start]
    for node in queue:
        if node == target:
            chain = [node]
            while parent[chain[-1]] is not None:
                chain.append(parent[chain[-1]])
            return chain[::-1]
        for nxt in sorted(graph.get(node, ())):
            if nxt not in parent:
                parent[nxt] = node
                queue.append(nxt)
    return None


def test_import_chain_known_answers():
    graph = {"a": {"b", "c"}, "b": {"d"}, "c": {"d"}, "d": {"e"}, "e": set()}
    assert import_chain(graph, "a", "e") == ["a", "b", "d", "e"]
    assert import_chain(graph, "c", "b") is None


def test_no_deploy_module_imports_training_or_evaluation_even_lazily():
    graph = import_graph()
    assert "flownav_minimal.deploy.torch_backend" in DEPLOY_MODULES
    chains = [chain for start in DEPLOY_MODULES for target in NOT_ON_THE_ROBOT
              if (chain := import_chain(graph, start, target))]
    assert chains == [], "deploy/ must not reach train or evaluate: " + "; ".join(" -> ".join(c) for c in chains)


def test_the_robots_path_loads_neither_training_nor_evaluation(tmp_path):
    """In a fresh interpreter: import flownav_minimal.deploy and every module of it, then load
    a checkpoint as the nodes do (deploy.load_model on a run folder's checkpoints/latest, the
    PyTorch backend); neither train nor evaluate is in sys.modules afterwards."""
    pointer = tmp_path / "run" / "checkpoints" / "latest"
    write_latest(save_checkpoint(checkpoint_path(tmp_path / "run", 1), build_model("tiny", use_depth=False)))
    script = textwrap.dedent(f"""
        import importlib
        import sys

        for name in {DEPLOY_MODULES!r}:
            importlib.import_module(name)
        model = importlib.import_module("flownav_minimal.deploy").load_model({str(pointer)!r}, jit=False)
        assert type(model).__name__ == "FlowNav", type(model)
        print(" ".join(sorted(name for name in sys.modules if name.startswith("flownav_minimal"))))
    """)
    result = subprocess.run([sys.executable, "-c", script], cwd=PACKAGE.parent, capture_output=True, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(PACKAGE.parent)},
                            timeout=300)
    assert result.returncode == 0, result.stderr
    loaded = set(result.stdout.split())
    assert {"flownav_minimal.deploy.torch_backend", "flownav_minimal.runs"} <= loaded
    assert loaded.isdisjoint(NOT_ON_THE_ROBOT), sorted(loaded & set(NOT_ON_THE_ROBOT))
