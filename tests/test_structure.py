"""Package structure: no import cycles, every module imports first, short functions."""

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "ccm_casadi"

#: Modules whose functions must stay short (issue 12: about 80 lines at most, counted
#: without the docstring).
SHORT = ["ccm_casadi/run.py", "ccm_casadi/run_cache.py", "ccm_casadi/scenario.py",
         "ccm_casadi/benchmark.py", "benchmarks/bench_controller.py"]
MAX_LINES = 80


def _modules() -> dict:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.with_suffix("").relative_to(ROOT).parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        out[name] = path
    return out


def _imports_at_import_time(name: str, path: Path, modules: dict) -> set:
    """Package modules imported by the module's top level (not inside functions)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    nodes = list(tree.body)
    while nodes:   # top level, including if/try blocks, but not function or class bodies
        node = nodes.pop()
        if isinstance(node, (ast.If, ast.Try)):
            nodes.extend(ast.iter_child_nodes(node))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[:len(package.split(".")) - node.level + 1]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            for alias in node.names:
                sub = f"{mod}.{alias.name}"
                found.add(sub if sub in modules else mod)
        elif isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
    return {m for m in found if m in modules and m != name}


def test_no_import_cycles():
    modules = _modules()
    graph = {name: _imports_at_import_time(name, path, modules)
             for name, path in modules.items()}
    state = {}

    def visit(node, trail):
        state[node] = "open"
        for nxt in sorted(graph[node]):
            if state.get(nxt) == "open":
                cycle = trail[trail.index(nxt):] + [nxt] if nxt in trail else [node, nxt]
                pytest.fail("import cycle: " + " -> ".join(cycle))
            if nxt not in state:
                visit(nxt, trail + [nxt])
        state[node] = "done"

    for name in sorted(graph):
        if name not in state:
            visit(name, [name])


def test_every_module_imports_first():
    """Each module imported first in a fresh module table (an import cycle fails here)."""
    names = sorted(n for n in _modules() if not n.endswith("__main__"))
    script = (
        "import importlib, sys\n"
        f"for name in {names!r}:\n"
        "    for m in [m for m in sys.modules if m == 'ccm_casadi' or "
        "m.startswith('ccm_casadi.')]:\n"
        "        del sys.modules[m]\n"
        "    importlib.import_module(name)\n"
        "print('ok')\n")
    proc = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                          cwd=ROOT)
    assert proc.returncode == 0 and proc.stdout.strip() == "ok", proc.stderr[-2000:]


def test_resolve_scenario_lives_in_scenario():
    from ccm_casadi import run, scenario
    assert run.resolve_scenario is scenario.resolve_scenario
    assert "resolve_scenario" in (PACKAGE / "scenario.py").read_text()
    assert "def resolve_scenario" not in (PACKAGE / "run.py").read_text()


@pytest.mark.parametrize("relative", SHORT)
def test_functions_are_short(relative):
    tree = ast.parse((ROOT / relative).read_text(encoding="utf-8"))
    long = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            lines = node.end_lineno - node.lineno + 1
            first = node.body[0]
            if (isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant)
                    and isinstance(first.value.value, str)):
                lines -= first.end_lineno - first.lineno + 1
            if lines > MAX_LINES:
                long.append(f"{node.name} ({lines} lines without its docstring)")
    assert long == [], f"{relative}: " + ", ".join(long)
