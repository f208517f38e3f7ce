"""Command-line conventions shared by every dronetwin tool (``bridge``, ``physical``, ``twin``,
``learning``, ``python -m experiments``).

* :class:`Parser` -- an :class:`argparse.ArgumentParser` whose errors are one line on stderr
  (``PROG: error: MESSAGE``) with exit code 2, instead of the whole usage block, and which
  does not accept abbreviated options.
* Argument types that say what they want in that one line: :func:`positive_int`,
  :func:`nonneg_int`, :func:`positive_float`, :func:`nonneg_float`, :func:`number`.
"""

from __future__ import annotations

import argparse
import math
from typing import Any


class Parser(argparse.ArgumentParser):
    """One-line errors, exit code 2, no option abbreviations; subparsers are the same kind."""

    def __init__(self, *a: Any, **kw: Any) -> None:
        kw.setdefault("allow_abbrev", False)
        super().__init__(*a, **kw)

    def error(self, message: str) -> None:  # argparse's contract: does not return
        self.exit(2, f"{self.prog}: error: {message}\n")

    def add_subparsers(self, **kw: Any) -> Any:
        kw.setdefault("parser_class", Parser)
        return super().add_subparsers(**kw)


def first_paragraph(doc: str | None) -> str:
    """A module docstring's first paragraph as one line (a description that ends where its
    sentence does, not at the end of the first source line)."""
    para = (doc or "").strip().split("\n\n")[0]
    return " ".join(line.strip() for line in para.splitlines())


def _num(text: str, kind: type) -> Any:
    try:
        value = kind(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {'an integer' if kind is int else 'a number'}, "
                                         f"got {text!r}") from None
    if kind is float and not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def number(text: str) -> float:
    """Any finite number."""
    return _num(text, float)


def positive_int(text: str) -> int:
    """An integer >= 1."""
    value = _num(text, int)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {text!r}")
    return value


def port_number(text: str) -> int:
    """A TCP port, 1..65535."""
    value = positive_int(text)
    if value > 65535:
        raise argparse.ArgumentTypeError(f"not a TCP port (1..65535): {text!r}")
    return value


def nonneg_int(text: str) -> int:
    """An integer >= 0."""
    value = _num(text, int)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """A finite number > 0."""
    value = _num(text, float)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text!r}")
    return value


def nonneg_float(text: str) -> float:
    """A finite number >= 0."""
    value = _num(text, float)
    if value < 0:
        raise argparse.ArgumentTypeError(f"must be >= 0, got {text!r}")
    return value


def zenoh_options(ap: argparse.ArgumentParser, listen_help: str, connect_help: str,
                  modes: tuple = ("router", "peer", "client"), mode_default: str = "the process's own default",
                  keys: bool = True) -> Any:
    """The zenoh options every process and tool shares; returns the argument group."""
    g = ap.add_argument_group("zenoh")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", help=listen_help)
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", help=connect_help)
    g.add_argument("--mode", choices=modes, default=None,
                   help=f"zenoh mode (default: the --zenoh-config file's, else {mode_default})")
    g.add_argument("--zenoh-config", metavar="FILE",
                   help="a zenoh JSON5 config file; the project's defaults (mode, endpoints, multicast scouting "
                        "off) apply only where it is silent, and --listen / --connect / --mode / --cfg win over it")
    g.add_argument("--cfg", action="append", default=[], metavar="PATH:JSON",
                   help="zenoh config override, e.g. 'transport/auth/usrpwd/user:\"twin\"' (repeatable)")
    if keys:
        g.add_argument("--keys", metavar="DIR",
                       help="keys directory made by `bridge keys new DIR` (default: the scenario's "
                            "live.auth_key_file, else the variable named by live.auth_key_env, DRONETWIN_KEY)")
    return g


__all__ = ["Parser", "first_paragraph", "zenoh_options", "number", "positive_int", "port_number", "nonneg_int", "positive_float", "nonneg_float"]
