"""Layered TOML files: ``[scenario] extends = "base.toml"`` merges a base file under this one.

The one home of ``extends``: :mod:`physical.scenario` validates what this returns, and the
``bridge`` CLI reads a scenario's fleet and link names through it without knowing anything
else about scenarios.

``extends`` resolves relative to the file that names it, and the file it names must lie
inside an allowed directory tree: the directory of the top file, or one of the *search
path* (the project's ``scenarios/`` directory, and every directory listed in the
``DRONETWIN_SCENARIO_PATH`` environment variable, separated by ``os.pathsep``).  A path
leaving those trees (``../../etc/passwd``, a symlink out) is refused, naming the file and
the key.  Chains are at most 8 deep and may not loop.
"""

from __future__ import annotations

import os
import tomllib
from pathlib import Path
from typing import Any

from .errors import ConfigError

#: the project's scenarios directory (always on the search path)
SCENARIOS_DIR = Path(__file__).resolve().parent.parent / "scenarios"
SEARCH_PATH_ENV = "DRONETWIN_SCENARIO_PATH"
MAX_DEPTH = 8


class TomlFileError(ConfigError):
    """A layered TOML file is missing, not TOML, or its ``extends`` is refused."""

    def __init__(self, file: str | Path, key: str, message: str):
        self.file, self.key, self.message = str(file), key, message
        super().__init__(f"{self.file}: {key}: {message}" if key else f"{self.file}: {message}")


def search_path() -> list[Path]:
    """The directories ``extends`` may reach besides the top file's own tree."""
    dirs = [SCENARIOS_DIR]
    for item in os.environ.get(SEARCH_PATH_ENV, "").split(os.pathsep):
        if item.strip():
            dirs.append(Path(item).expanduser())
    return dirs


def merge(base: dict, top: dict) -> dict:
    """``top`` over ``base``, tables merged key by key."""
    out = dict(base)
    for k, v in top.items():
        out[k] = merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _inside(path: Path, roots: list[Path]) -> bool:
    for root in roots:
        try:
            path.relative_to(root.resolve())
            return True
        except ValueError:
            continue
    return False


def read_text(path: str | Path) -> str:
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise TomlFileError(p, "", "no such file") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError, OSError) as e:
        raise TomlFileError(p, "", f"cannot read: {e}") from None


def read_layered(text: str, file: str | Path, roots: list[Path] | None = None, _chain: tuple = ()) -> dict:
    """Parse ``text`` (the contents of ``file``) and merge its ``extends`` chain under it."""
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise TomlFileError(file, "", f"invalid TOML: {e}") from None
    if "extends" in doc:
        raise TomlFileError(file, "extends", "belongs in the [scenario] table: [scenario] extends = \"base.toml\"")
    table = doc.get("scenario")
    ext = table.get("extends", "") if isinstance(table, dict) else ""
    if not ext:
        return doc
    if not isinstance(ext, str):
        raise TomlFileError(file, "scenario.extends", "expected a file name")
    here = Path(file)
    if roots is None:
        roots = [here.resolve().parent if str(file) != "<string>" else Path.cwd().resolve(), *search_path()]
        _chain = (here.resolve(),) if str(file) != "<string>" else ()
    if len(_chain) >= MAX_DEPTH:
        raise TomlFileError(file, "scenario.extends", f"a chain of extends deeper than {MAX_DEPTH}")
    base_path = (here.parent / ext) if str(file) != "<string>" else Path(ext)
    resolved = base_path.resolve()
    if not _inside(resolved, roots):
        shown = ", ".join(str(r) for r in roots)
        raise TomlFileError(file, "scenario.extends",
                            f"{ext!r} lies outside the allowed directories ({shown}; add one to {SEARCH_PATH_ENV})")
    if resolved in _chain:
        raise TomlFileError(file, "scenario.extends", f"{ext!r} extends itself (a loop)")
    try:
        base_text = resolved.read_text(encoding="utf-8")
    except OSError:
        raise TomlFileError(file, "scenario.extends", f"cannot read {base_path}") from None
    base = read_layered(base_text, base_path, roots, _chain + (resolved,))
    if isinstance(base.get("scenario"), dict):
        base["scenario"].pop("extends", None)
    return merge(base, doc)


def load_layered(path: str | Path) -> dict:
    """Read ``path`` and its ``extends`` chain into one merged document."""
    return read_layered(read_text(path), path)


__all__ = ["TomlFileError", "read_layered", "load_layered", "merge", "search_path", "SCENARIOS_DIR",
           "SEARCH_PATH_ENV"]
