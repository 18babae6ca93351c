"""The project's modules import each other without circles, and node processes start lean.

The import graph is read with :mod:`ast` from the source (module-level imports only: those
run when a module is imported; ``if TYPE_CHECKING:`` blocks are skipped), so the test needs
no imports of the project itself.
"""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("common", "vehicle_side", "operator_side", "netem", "tools")


def project_modules() -> dict[str, Path]:
    """Dotted name → source file of every module of the project's packages."""
    out = {}
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            parts = path.relative_to(ROOT).with_suffix("").parts
            out[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _module_level(body: list[ast.stmt], deep: bool = False):
    """Import statements run at import time: top level, and inside top-level try/if/with;
    ``deep``: also those inside functions and classes (run when they are called)."""
    for node in body:
        if isinstance(node, ast.Import | ast.ImportFrom):
            yield node
        elif deep and isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
            yield from _module_level(node.body, deep)
        elif isinstance(node, ast.If):
            if not _is_type_checking(node):
                yield from _module_level(node.body, deep)
            yield from _module_level(node.orelse, deep)
        elif isinstance(node, ast.Try):
            for block in (node.body, node.orelse, node.finalbody,
                          *(h.body for h in node.handlers)):
                yield from _module_level(block, deep)
        elif isinstance(node, ast.With | ast.For | ast.While) and deep:
            yield from _module_level(node.body, deep)
        elif isinstance(node, ast.With):
            yield from _module_level(node.body)


def import_graph(modules: dict[str, Path], deep: bool = False) -> dict[str, set[str]]:
    """Module → the project modules it imports at module level (``deep``: anywhere)."""
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        is_pkg = path.name == "__init__.py"
        deps: set[str] = set()
        for node in _module_level(ast.parse(path.read_text(), str(path)).body, deep):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                base = node.module or ""
                if node.level:  # relative: from the module's package upwards
                    pkg = name.split(".") if is_pkg else name.split(".")[:-1]
                    pkg = pkg[:len(pkg) - node.level + 1]
                    base = ".".join([*pkg, base] if base else pkg)
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base
                           for a in node.names]
            for t in targets:
                while t and t not in modules:  # "a.b.c" of a non-module attribute → "a.b"
                    t = t.rpartition(".")[0]
                if t and t != name:
                    deps.add(t)
        graph[name] = deps
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_the_graph_reader_sees_imports_and_cycles():
    mods = project_modules()
    graph = import_graph(mods)
    assert "tools.cli_common" in graph["tools.cmd_run"]
    assert "common.track" not in graph["tools.runner"]  # imported in a function only
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_no_import_cycles_among_the_project_modules():
    assert cycles(import_graph(project_modules())) == []


def test_no_import_cycles_in_tools_even_through_imports_inside_functions():
    """The command line's modules may import lazily (fast ``srpt --help``), but not in
    circles: shared helpers live in modules of their own (tools/cli_common.py)."""
    mods = {k: v for k, v in project_modules().items() if k.startswith("tools")}
    assert cycles(import_graph(mods, deep=True)) == []


@pytest.mark.parametrize("module, absent", [
    ("netem.proxy", ("scipy", "casadi", "matplotlib", "rerun")),
    ("netem.models", ("scipy",)),
    ("operator_side.node", ("scipy", "casadi", "matplotlib", "rerun")),
    ("vehicle_side.node", ("scipy", "matplotlib", "rerun")),
    ("common.track", ("scipy", "casadi", "matplotlib", "rerun")),
    ("tools.cli", ("numpy", "scipy", "casadi", "matplotlib", "rerun", "zenoh")),
    ("tools.runner", ("scipy", "casadi", "matplotlib", "rerun")),
])
def test_node_modules_import_only_what_their_role_needs(module, absent):
    code = (f"import sys, {module}; import tools.cli; tools.cli.build_parser(); "
            f"print(' '.join(m for m in {absent!r} if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    assert out.strip() == ""


def test_building_and_projecting_on_the_track_needs_no_scipy():
    """What a node does with the track at start-up (load it, the first global projection,
    the lane changes' root) runs on numpy and the compiled projection alone."""
    code = ("import sys; from common.config import load_config; from tools import runner; "
            "t = runner.load_track(load_config(None, [])); t.project(1.0, 0.5); "
            "t.project_many([1.0], [0.5]); "
            "print(' '.join(m for m in ('scipy', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    assert out.strip() == ""


def test_the_launcher_starts_the_node_processes_before_heavy_imports(tmp_path):
    """``srpt run`` over Zenoh asks its fork server for the three nodes before it imports
    casadi, zenoh or the track itself (the report's table is formatted after the run;
    numpy is there for the preflight's link models), and the server, which imports them
    for the nodes, was started before the launcher's checks (tools/node_process.py)."""
    heavy = ("casadi", "zenoh", "scipy", "common.track", "common.metrics")
    code = ("import sys, tools.cli, tools.node_process, tools.preflight\n"
            "from multiprocessing import forkserver\n"
            "class Spawned(Exception): pass\n"
            "checked = []\n"
            "check_run = tools.preflight.check_run\n"
            "def check(cfg):\n"
            "    checked.append(forkserver._forkserver._forkserver_pid is not None)\n"
            "    return check_run(cfg)\n"
            "tools.preflight.check_run = check\n"
            "def start(self, *a, **k):\n"
            f"    print(' '.join(m for m in {heavy!r} if m in sys.modules) or 'none', checked)\n"
            "    raise Spawned\n"
            "tools.node_process.NodeProcess.__init__ = start\n"
            "try:\n"
            f"    tools.cli.main(['run', '--transport', 'zenoh', '--out-dir', {str(tmp_path)!r}])\n"
            "except Spawned:\n"
            "    pass\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         check=True, cwd=ROOT).stdout
    assert out.strip() == "none [True]"


def test_the_command_table_names_what_each_module_registers():
    """``tools.cli.COMMANDS`` (which module a command's parser comes from, so that a
    command imports no other command's module) against what the modules register."""
    import argparse
    import importlib

    from tools import cli

    for command, module in cli.COMMANDS.items():
        sub = argparse.ArgumentParser().add_subparsers()
        importlib.import_module(module).register(sub)
        assert command in sub.choices, (command, module)
    whole = cli.build_parser()._subparsers._group_actions[0].choices
    assert list(whole) == list(cli.COMMANDS)


def test_a_command_imports_no_other_commands_module():
    """``srpt vehicle …`` (a node's start) and ``srpt run`` build their own parser only;
    ``srpt --help`` and an unknown command get the whole one."""
    code = ("import sys, tools.cli\n"
            "p = tools.cli.build_parser(sys.argv[1])\n"
            "print(' '.join(sorted(m for m in sys.modules if m.startswith('tools.cmd_'))))")
    def loaded(command):
        return subprocess.run([sys.executable, "-c", code, command], capture_output=True,
                              text=True, check=True, cwd=ROOT).stdout.split()
    assert loaded("vehicle") == ["tools.cmd_nodes"]
    # srpt run has the station's options, which have the nodes' options
    assert loaded("run") == ["tools.cmd_nodes", "tools.cmd_run", "tools.cmd_station"]
    from tools import cli
    assert loaded("--help") == sorted(set(cli.COMMANDS.values()))
    out = subprocess.run([sys.executable, "-m", "tools.cli", "nonsense"], capture_output=True,
                         text=True, cwd=ROOT)
    assert out.returncode == 2 and "'run'" in out.stderr and "'export'" in out.stderr
