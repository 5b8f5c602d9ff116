"""Files evtool writes and reads back: private files (0600 from creation), output directories
that are never destroyed unless they are evtool's own (or the user says ``--overwrite``), and
the YAML mappings of manifests and run configurations.

hloc's habit: a step writes into its own directory and never silently deletes someone else's
files. An output directory is *ours* when it holds :data:`OUTPUT_MARKER`, a small YAML file the
step wrote last (its ``kind``, the command that wrote it, evtool's version): a file of the
output's own (a map's ``localizer.npz``, a scene's ``scene.yaml``, an image folder's
``images.txt``) is no proof, since a user's folder can hold one too (every ECD recording has
an ``images.txt``). An output of ours of the same kind is replaced: built beside it and swapped
in on success (:func:`replace_on_success`). A non-empty directory without the marker, or with
another kind's, is refused unless ``overwrite`` is set; a directory that is or holds one of the
command's inputs is refused even then. So is an existing output file
(:func:`check_output_file`), and an output planned larger than a cap
(:func:`check_planned_bytes`) before any byte is written.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import yaml

from runtime.errors import EvtoolError


def write_private(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path``, mode 0600 from its creation (no moment where it is wider);
    atomic (a temporary file renamed into place)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        os.fchmod(fd, 0o600)  # an existing temporary file is narrowed too
        with os.fdopen(fd, "wb") as f:
            f.write(data)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)
    return path


def make_private(path: str | Path) -> None:
    """Narrow an existing file to 0600."""
    os.chmod(path, 0o600)


OUTPUT_MARKER = ".evtool-output.yaml"


def evtool_version() -> str:
    """The installed evtool-privloc version ("unknown" when run from a bare source tree)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("evtool-privloc")
    except PackageNotFoundError:  # run from a source tree
        return "unknown"


def mark_output(path: str | Path, kind: str, command: str) -> None:
    """Write the marker that makes ``path`` an output of ours of ``kind`` (``command``: the
    evtool command that wrote it, e.g. ``evtool map``)."""
    (Path(path) / OUTPUT_MARKER).write_text(yaml.safe_dump(
        {"kind": kind, "written_by": command, "evtool_version": evtool_version()}, sort_keys=False))


def output_kind(path: str | Path) -> str | None:
    """The kind the marker of a directory says, None when it has no readable marker."""
    p = Path(path) / OUTPUT_MARKER
    if not p.is_file() or p.is_symlink():
        return None
    try:
        data = yaml.safe_load(p.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return None
    if not isinstance(data, dict) or not str(data.get("written_by", "")).startswith("evtool "):
        return None
    kind = data.get("kind")
    return kind if isinstance(kind, str) else None


def check_replaceable(path: str | Path, kind: str, *, what: str = "output",
                      overwrite: bool = False, inputs: Iterable[str | Path] = ()) -> Path:
    """Refuse, before any work, an output directory that must not be replaced: a file, one
    that is or holds one of ``inputs`` (even with ``overwrite``), a non-empty directory that is
    not an output of ours of ``kind`` (unless ``overwrite``: the user said so)."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise EvtoolError(f"{path}: exists and is not a directory; choose another {what} path")
    refuse_inputs_inside(path, list(inputs), what)
    if path.is_dir() and any(path.iterdir()) and not overwrite:
        found = output_kind(path)
        if found != kind:
            held = (f"holds an evtool {found}, not an evtool {what}" if found is not None else
                    f"not empty and not an evtool {what} (no {OUTPUT_MARKER} of evtool's)")
            raise EvtoolError(f"{path}: {held}; choose another path or pass --overwrite "
                              "(which deletes what it holds)")
    return path


def refuse_inputs_inside(out: str | Path, inputs: list[str | Path], what: str = "output") -> None:
    """Refuse an output directory that is, or holds, one of the command's ``inputs`` (replacing
    it would delete them)."""
    o = Path(out).resolve()
    for i in inputs:
        p = Path(i).resolve()
        if p == o or o in p.parents:
            raise EvtoolError(f"{out}: holds the input {i}; choose another {what} path")


@contextmanager
def replace_on_success(path: str | Path, kind: str, *, command: str, what: str = "output",
                       overwrite: bool = False, inputs: Iterable[str | Path] = ()
                       ) -> Iterator[Path]:
    """Yield an empty temporary directory next to ``path``; when the block succeeds it is
    marked as an output of ``kind`` written by ``command`` and takes ``path``'s place (an old
    output of ours is replaced whole); when it fails it is removed and ``path`` is left exactly
    as it was. Refuses first what :func:`check_replaceable` refuses."""
    path = check_replaceable(path, kind, what=what, overwrite=overwrite, inputs=inputs)
    path.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(path)  # a killed earlier run's, named by its process id
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.", dir=path.parent))
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp's 0700 would outlive the swap: a plain mkdir's mode
    try:
        yield tmp
        mark_output(tmp, kind, command)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    old = None  # the new directory takes the old one's place whole
    if path.exists():
        old = Path(tempfile.mkdtemp(prefix=f".{path.name}.{os.getpid()}.old.", dir=path.parent))
        os.replace(path, old / "x")
    os.replace(tmp, path)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def check_output_file(path: str | Path, *, overwrite: bool = False, what: str = "output") -> Path:
    """A file to write: refused when it is a directory, or an existing file unless
    ``overwrite`` (a step never replaces a file it cannot tell is its own)."""
    path = Path(path)
    if path.is_dir():
        raise EvtoolError(f"{path}: is a directory; give the {what} file's path")
    if path.exists() and not overwrite:
        raise EvtoolError(f"{path}: exists; choose another {what} path or pass --overwrite")
    if not path.parent.exists():
        try:
            path.parent.mkdir(parents=True)
        except OSError as e:
            raise EvtoolError(f"{path.parent}: cannot create the folder ({e.strerror})") from None
    return path


@contextmanager
def written_on_success(path: Path) -> Iterator[Path]:
    """Yield where to write ``path``'s new content: a temporary file next to it that replaces
    it only when the block succeeds (a failure midway, a full disk, leaves the old file as it
    was); a path that exists and is not a regular file (``/dev/null``) is written directly."""
    if path.exists() and not path.is_file():
        yield path
        return
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        yield tmp
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, path)


def check_planned_bytes(planned: int, limit: int, what: str, option: str) -> None:
    """Refuse, before writing anything, an output larger than ``limit`` bytes (``option``
    raises the cap)."""
    if planned > limit:
        raise EvtoolError(f"{what} would be {planned / 1e9:.3g} GB, above the cap of "
                          f"{limit / 1e9:.3g} GB; pass {option} to allow it")


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def remove_stale_temporaries(path: Path) -> list[Path]:
    """The temporary directories that runs killed before they finished left next to ``path``
    (``.<name>.<pid>.*`` whose process is gone); returns what was removed."""
    removed = []
    for p in path.parent.glob(f".{path.name}.*"):
        parts = p.name[len(path.name) + 2:].split(".")
        if p.is_dir() and parts[0].isdigit() and int(parts[0]) != os.getpid() \
                and not _pid_alive(int(parts[0])):
            shutil.rmtree(p, ignore_errors=True)
            removed.append(p)
    return removed


def read_yaml_mapping(path: Path, missing: str, what: str) -> dict[str, Any]:
    """A YAML file that must hold a mapping; one-line errors naming the file (``missing`` when
    it does not exist, else ``what`` it should have been)."""
    if not path.is_file():
        raise EvtoolError(missing)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise EvtoolError(f"{path}: unreadable {what} (not UTF-8 text)") from None
    except yaml.YAMLError as e:
        raise EvtoolError(f"{path}: unreadable {what} ({' '.join(str(e).split())[:300]})") from None
    if not isinstance(data, dict):
        raise EvtoolError(f"{path}: not a {what} (no mapping)")
    return data
