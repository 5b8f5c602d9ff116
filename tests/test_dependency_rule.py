"""The rooms and their rules (CONTRIBUTING.md "Layout"): ``runtime`` never imports torch, onnx or
``toolkit``; ``runtime.device`` stays light (no server code, no fastapi / uvicorn / pycolmap);
``runtime.server`` holds no device code; ``runtime.io`` and the shared modules belong to neither
side. Checked twice: every import statement in the source (lazy ones inside functions too), and
what a fresh interpreter actually loads when it imports every module of a room. The CLI's help
works without torch (DESIGN §2)."""

from __future__ import annotations

import ast
import json
import pkgutil
import subprocess
import sys
from pathlib import Path

import pytest

import runtime
from tests.conftest import REPO

BLOCK_TORCH = """
import sys, importlib.abc
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split('.')[0] in ('torch', 'onnx'):
            raise ImportError('blocked for the test: ' + name)
sys.meta_path.insert(0, Block())
"""

HEAVY = ("torch", "onnx", "toolkit", "export")  # never in runtime/
SERVER_STACK = ("fastapi", "uvicorn", "starlette", "pycolmap")

# room -> the module prefixes its source may never import (any import statement)
SOURCE_RULES: dict[str, tuple[str, ...]] = {
    "runtime": HEAVY,
    "runtime/device": HEAVY + SERVER_STACK + ("runtime.server",),
    "runtime/server": HEAVY + ("runtime.device",),
    "runtime/io": HEAVY + ("runtime.device", "runtime.server"),
}
# room (package or the shared top-level modules) -> what importing all of it must not load
LOAD_RULES: dict[str, tuple[str, ...]] = {
    "runtime.device": ("torch", "onnx", "toolkit", "runtime.server") + SERVER_STACK,
    "runtime.server": ("torch", "onnx", "toolkit", "runtime.device"),
    "runtime.io": ("torch", "onnx", "toolkit", "runtime.device", "runtime.server") + SERVER_STACK,
    "shared": ("torch", "onnx", "toolkit", "runtime.device", "runtime.server"),
}


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO, timeout=300)


def _hits(name: str, banned: tuple[str, ...]) -> bool:
    return any(name == b or name.startswith(b + ".") for b in banned)


def _imports(path: Path) -> list[tuple[int, str]]:
    """(line, absolute module) of every import statement in a file."""
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out += [(node.lineno, node.module)] + [(node.lineno, f"{node.module}.{a.name}")
                                                   for a in node.names]
    return out


def _modules(room: str) -> list[str]:
    if room == "shared":
        return sorted(f"runtime.{m.name}" for m in pkgutil.iter_modules(runtime.__path__) if not m.ispkg)
    pkg = __import__(room, fromlist=["_"])
    return [room] + sorted(m.name for m in pkgutil.walk_packages(pkg.__path__, room + "."))


def test_the_rooms_exist() -> None:
    for room in ("runtime/io", "runtime/device", "runtime/server", "toolkit/train", "toolkit/audit",
                 "toolkit/eval", "toolkit/models", "toolkit/simulator"):
        assert (REPO / room / "__init__.py").is_file(), room
    assert "runtime.device.voxel" in _modules("runtime.device")
    assert "runtime.server.app" in _modules("runtime.server")
    assert {"runtime.bundle", "runtime.split_runtime"} <= set(_modules("shared"))


@pytest.mark.parametrize("room", sorted(SOURCE_RULES))
def test_no_import_statement_crosses_a_room(room: str) -> None:
    banned = SOURCE_RULES[room]
    files = sorted((REPO / room).rglob("*.py"))
    assert files
    bad = [f"{p.relative_to(REPO)}:{line} imports {name}" for p in files for line, name in _imports(p)
           if _hits(name, banned)]
    assert not bad, bad


@pytest.mark.parametrize("room", sorted(LOAD_RULES))
def test_importing_a_room_loads_nothing_it_must_not(room: str) -> None:
    mods = _modules(room)
    code = ("import importlib, json, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "print(json.dumps(sorted(sys.modules)))\n")
    r = _run(code)
    assert r.returncode == 0, r.stderr + r.stdout
    loaded = json.loads(r.stdout.strip().splitlines()[-1])
    bad = [m for m in loaded if _hits(m, LOAD_RULES[room])]
    assert not bad, f"importing {room} loads {bad}"


def test_runtime_loads_neither_toolkit_nor_export() -> None:
    """The direction of the arrows: toolkit -> runtime, export -> runtime, never back (a fresh
    interpreter importing all of runtime loads neither)."""
    mods = _modules("runtime") + _modules("shared")
    r = _run("import importlib, sys\n"
             f"for m in {mods!r}: importlib.import_module(m)\n"
             "print([k for k in sys.modules if k.split('.')[0] in ('toolkit', 'export', 'torch', 'onnx')])\n")
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip().splitlines()[-1] == "[]"


def test_every_help_works_without_torch() -> None:
    code = BLOCK_TORCH + """
import click, typer
from typer.main import get_command
from toolkit.cli import app
cmd = get_command(app)
def walk(c, path):
    yield path
    if isinstance(c, click.Group):
        for name, sub in c.commands.items():
            yield from walk(sub, path + [name])
for path in walk(cmd, []):
    try:
        cmd.main(path + ['--help'], standalone_mode=False, prog_name='evtool')
    except SystemExit:
        pass
print('HELP-OK')
"""
    r = _run(code)
    assert r.returncode == 0, r.stderr
    assert "HELP-OK" in r.stdout


def test_the_command_line_is_one_small_module_per_group() -> None:
    """``toolkit/cli/`` holds a module per command group, none over 300 lines, and every command
    of the app is defined in one of them (none left in a catch-all)."""
    from toolkit.cli import app

    folder = REPO / "toolkit" / "cli"
    sizes = {p.name: len(p.read_text().splitlines()) for p in folder.glob("*.py")}
    assert not {n: s for n, s in sizes.items() if s > 300}, sizes
    assert not (REPO / "toolkit" / "cli.py").exists()

    def callbacks(group):  # noqa: ANN001, ANN202
        for c in group.registered_commands:
            yield c.callback
        for g in group.registered_groups:
            yield from callbacks(g.typer_instance)

    mods = {cb.__module__ for cb in callbacks(app)}
    assert mods <= {f"toolkit.cli.{p.stem}" for p in folder.glob("*.py")} - {"toolkit.cli.common"}, mods
    assert len(mods) >= 8


def test_every_name_the_benches_and_tests_import_exists() -> None:
    """The benches are not imported by the suite: a module split or a name made public would
    leave a bench importing what is gone. Every ``from evtool_module import name`` in bench/ and
    tests/ resolves (a module, or a name in one)."""
    import importlib

    missing = []
    for f in sorted([*(REPO / "bench").glob("*.py"), *(REPO / "tests").glob("*.py")]):
        for node in ast.walk(ast.parse(f.read_text())):
            if not (isinstance(node, ast.ImportFrom) and node.module
                    and node.module.split(".")[0] in ("runtime", "toolkit", "export")):
                continue
            module = importlib.import_module(node.module)
            for alias in node.names:
                if not hasattr(module, alias.name):
                    try:
                        importlib.import_module(f"{node.module}.{alias.name}")
                    except ImportError:
                        missing.append(f"{f.relative_to(REPO)}: {node.module}.{alias.name}")
    assert missing == []
