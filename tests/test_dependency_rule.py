"""DESIGN §2: runtime never imports torch or onnx; the CLI's help works without torch."""

from __future__ import annotations

import pkgutil
import subprocess
import sys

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


def _run(code: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          cwd=REPO, timeout=300)


def test_runtime_imports_no_torch_or_onnx() -> None:
    mods = sorted(m.name for m in pkgutil.walk_packages(runtime.__path__, "runtime."))
    assert "runtime.events" in mods and "runtime.voxel" in mods
    code = ("import importlib, sys\n"
            f"for m in {mods!r}: importlib.import_module(m)\n"
            "bad = sorted(k for k in sys.modules if k.split('.')[0] in ('torch', 'onnx'))\n"
            "print('BAD', bad)\n"
            "assert not bad, bad\n")
    r = _run(code)
    assert r.returncode == 0, r.stderr + r.stdout
    assert "BAD []" in r.stdout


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
