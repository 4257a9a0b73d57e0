"""Argument parsing and early path checks shared by the command-line front ends.

Light on purpose (the standard library and tyro only): the commands parse and check their
arguments with these before importing torch or nerfstudio, so a typo fails at once. It imports
nothing of the package, so every layer may use it: the commands of ``oig_nerfstudio.scripts`` and
the synthetic generator's ``oig-synthetic`` (:mod:`oig_nerfstudio.synthetic.scene`).

- :func:`parse`: ``tyro.cli`` where a list or tuple option may be repeated and the values add up:
  ``--text a --text b`` is ``--text a b`` (tyro alone keeps the last occurrence only). A repeated
  option replaces its default as a single occurrence does.
- :func:`require_file`, :func:`require_writable_file`, :func:`require_writable_folder`: raise
  :class:`CommandError` (a ``SystemExit``: the message goes to stderr, the exit status is 1)
  naming the path and what to do.
"""

from __future__ import annotations

import dataclasses
import os
import sys
import typing
from pathlib import Path
from typing import List, Optional, Sequence, Set, Type, TypeVar

import tyro

T = TypeVar("T")


class CommandError(SystemExit):
    """A bad argument or path, found before any work starts; the message says what to do."""

    def __init__(self, message: str):
        super().__init__(f"error: {message}")


def _is_sequence(tp) -> bool:
    """Whether a field's annotation is a list / tuple / sequence (through Optional and Annotated)."""
    origin = typing.get_origin(tp)
    if origin is typing.Annotated:
        return _is_sequence(typing.get_args(tp)[0])
    if origin is typing.Union:
        return any(_is_sequence(a) for a in typing.get_args(tp) if a is not type(None))
    return origin in (list, tuple, set, frozenset, typing.get_origin(Sequence[int]))


def list_flags(cls: type) -> Set[str]:
    """The ``--flag`` spellings (hyphens and underscores) of a dataclass's list and tuple fields."""
    hints = typing.get_type_hints(cls, include_extras=True)
    flags = set()
    for f in dataclasses.fields(cls):
        if _is_sequence(hints.get(f.name)):
            flags |= {f"--{f.name}", f"--{f.name.replace('_', '-')}"}
    return flags


def merge_repeated_flags(args: Sequence[str], flags: Set[str]) -> List[str]:
    """``--x a --y 1 --x b c`` -> ``--x a b c --y 1`` for the flags in ``flags`` (``--x=a`` too).

    The merged option stands where its first occurrence stood; other arguments keep their order.
    Values are the tokens after the flag up to the next token that starts with ``--``.
    """
    canonical = {flag: flag.replace("_", "-") for flag in flags}
    values: dict = {}
    out: List[object] = []  # tokens, and a (flag,) tuple where a merged option goes
    args = list(args)
    i = 0
    while i < len(args):
        token = args[i]
        if token == "--":  # everything after it is positional
            out.extend(args[i:])
            break
        name, eq, inline = token.partition("=")
        key = canonical.get(name) if name.startswith("--") else None
        i += 1
        if key is None:
            out.append(token)
            continue
        if key not in values:
            values[key] = []
            out.append((key,))
        if eq:
            values[key].append(inline)
            continue
        while i < len(args) and not args[i].startswith("--"):
            values[key].append(args[i])
            i += 1
    merged: List[str] = []
    for item in out:
        if isinstance(item, tuple):
            merged += [item[0], *values[item[0]]]
        else:
            merged.append(item)
    return merged


def parse(cls: Type[T], args: Optional[Sequence[str]] = None, **kwargs) -> T:
    """``tyro.cli(cls)`` with repeatable list options (see the module docstring)."""
    raw = list(sys.argv[1:] if args is None else args)
    return tyro.cli(cls, args=merge_repeated_flags(raw, list_flags(cls)), **kwargs)


def _nearest_existing(path: Path) -> Path:
    path = Path(os.path.abspath(path))
    while not path.exists() and path != path.parent:
        path = path.parent
    return path


def require_file(path: Optional[Path], flag: str, what: str) -> None:
    """``path`` must be an existing, readable file; ``what`` says what it should be."""
    if path is None:
        return
    path = Path(path)
    if not path.exists():
        raise CommandError(f"{flag} {path} does not exist: pass {what}")
    if path.is_dir():
        raise CommandError(f"{flag} {path} is a folder: pass {what}")
    if not os.access(path, os.R_OK):
        raise CommandError(f"{flag} {path} cannot be read (no permission): pass {what}")


def _require_creatable(path: Path, flag: str) -> None:
    anchor = _nearest_existing(path.parent)
    if not anchor.is_dir():
        raise CommandError(f"cannot write {flag} {path}: {anchor} is a file, not a folder; choose another path")
    if not os.access(anchor, os.W_OK | os.X_OK):
        raise CommandError(f"cannot write {flag} {path}: no write permission in {anchor}; choose a folder you can write")


def require_writable_file(path: Optional[Path], flag: str) -> None:
    """``path`` is a file this process can write: an existing writable file, or one it can create."""
    if path is None:
        return
    path = Path(path)
    if path.is_dir():
        raise CommandError(f"{flag} {path} is a folder: give a file path inside it, e.g. {path / 'out'}")
    if path.exists():
        if not os.access(path, os.W_OK):
            raise CommandError(f"cannot write {flag} {path}: the file is not writable; choose another path")
        return
    _require_creatable(path, flag)


def require_writable_folder(path: Path, flag: str) -> None:
    """``path`` is a folder this process can write into: an existing writable folder, or one it can create."""
    path = Path(path)
    if path.exists():
        if not path.is_dir():
            raise CommandError(f"{flag} {path} is a file: give a folder path")
        if not os.access(path, os.W_OK | os.X_OK):
            raise CommandError(f"cannot write into {flag} {path}: no write permission; choose a folder you can write")
        return
    _require_creatable(path, flag)


__all__ = [
    "CommandError",
    "list_flags",
    "merge_repeated_flags",
    "parse",
    "require_file",
    "require_writable_file",
    "require_writable_folder",
]
