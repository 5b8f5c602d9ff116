"""The user pages (README.md, CONTRIBUTING.md, docs/*.md; not docs/notebook/, the dated record):
each is short enough to read (<= 200 lines), and every ``evtool`` command they show names a
command that exists and only options that command takes, read off the CLI itself."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import pytest
import typer

from tests.conftest import REPO
from toolkit.cli import app

MAX_LINES = 200
USER_PAGES = sorted([REPO / "README.md", REPO / "CONTRIBUTING.md", *(REPO / "docs").glob("*.md")])


def _commands(text: str) -> list[str]:
    """Every evtool command line a page shows: in fenced blocks (continuations joined) and in
    inline code spans."""
    found = []
    for block in re.findall(r"```[a-z]*\n(.*?)```", text, flags=re.S):
        for line in block.replace("\\\n", " ").splitlines():
            line = line.split(" #")[0]
            for part in re.split(r"&&|;|\|(?!\|)", line):  # commands chained or piped
                m = re.search(r"(?:^|\s)(evtool\s.*)", part)
                if m:
                    found.append(m.group(1))
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    for span in re.findall(r"`([^`\n]+)`", prose):
        m = re.search(r"(?:^|\s)(evtool\s[^`]*)", span)
        if m:
            found.append(m.group(1))
    return found


def _is_group(cmd: Any) -> bool:
    return hasattr(cmd, "commands")  # typer's own click: its groups have subcommands


def _resolve(words: list[str]) -> tuple[Any, list[str]]:
    """The (click) command a command line names, and the path to it."""
    cmd: Any = typer.main.get_command(app)
    path: list[str] = []
    for w in words:
        if not _is_group(cmd):
            break
        sub = cmd.commands.get(w)
        if sub is None:
            break
        cmd, path = sub, [*path, w]
    return cmd, path


def _options(cmd: Any) -> set[str]:
    names = {"--help"}
    for p in cmd.params:
        names.update(o for o in [*p.opts, *p.secondary_opts] if o.startswith("--"))
    return names


@pytest.mark.parametrize("page", USER_PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_a_user_page_is_short_and_its_commands_parse(page: Path) -> None:
    text = page.read_text()
    lines = text.count("\n")
    assert lines <= MAX_LINES, f"{page.name}: {lines} lines (the dated record goes to docs/notebook/)"
    bad = []
    for line in _commands(text):
        words = line.split()[1:]
        cmd, path = _resolve(words)
        if _is_group(cmd):
            rest = words[len(path):]
            if rest and not rest[0].startswith("-") and rest[0] not in ("...", "COMMAND"):
                bad.append(f"{line!r}: no command {' '.join(['evtool', *path, rest[0]])}")
            continue
        unknown = sorted(set(re.findall(r"(?<![\w-])--[a-z][a-z0-9-]*", line)) - _options(cmd))
        if unknown:
            bad.append(f"{line!r}: evtool {' '.join(path)} takes no {', '.join(unknown)}")
    assert not bad, "\n".join(bad)


def test_the_pages_show_commands() -> None:
    """The parser above sees the commands (a page of commands it could not read would pass)."""
    readme = _commands((REPO / "README.md").read_text())
    assert any(c.startswith("evtool map") for c in readme)
    assert any(c.startswith("evtool client localize") for c in readme)
    assert _commands("```bash\nEVTOOL_TOKEN=a evtool serve SRV --token T \\\n  --port 1 # x\n```") == [
        "evtool serve SRV --token T    --port 1"]


def test_help_shows_no_restructuredtext() -> None:
    """Docstrings are reST for the library; --help shows them as plain text."""
    from typer.testing import CliRunner

    root = typer.main.get_command(app)
    stack: list[tuple[list[str], Any]] = [([], root)]
    seen = 0
    while stack:
        path, cmd = stack.pop()
        out = CliRunner().invoke(app, [*path, "--help"], env={"COLUMNS": "200"}).output
        assert "``" not in out and ":class:" not in out and ":func:" not in out, (path, out)
        seen += 1
        if _is_group(cmd):
            stack += [([*path, n], c) for n, c in cmd.commands.items()]
    assert seen > 25


HISTORY = re.compile(r"\bissues? #?\d+|(?<![\w-])20\d\d-\d\d-\d\d\b|\b(?:until|since) 20\d\d\b", re.I)


def test_library_code_says_what_it_does_not_its_history() -> None:
    """Docstrings and comments of the library (runtime/, toolkit/, export/) name no issue and no
    date: the history is in docs/notebook/ and git."""
    hits = [f"{p.relative_to(REPO)}:{i}: {line.strip()[:80]}"
            for room in ("runtime", "toolkit", "export") for p in sorted((REPO / room).rglob("*.py"))
            for i, line in enumerate(p.read_text().splitlines(), 1) if HISTORY.search(line)]
    assert not hits, "\n".join(hits)
