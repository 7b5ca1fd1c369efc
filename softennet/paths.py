"""Paths as files written for other machines should hold them: relative, never this machine's layout.

Reports, model cards, ``predict.json`` and ``stages.json`` are committed and read elsewhere, so a
path they record is written by :func:`portable_path`:

- inside the working folder (the repository, where ``softennet reproduce`` runs): relative to it,
  e.g. ``runs/674bf9c0295d``;
- inside the phantom cache: ``<phantom cache>/<hash>/Frames_S1`` (the cache root is
  ``$SOFTENNET_CACHE`` or ``~/.cache/softennet/phantom``, see :func:`phantom_cache_root`);
- inside the home folder: ``~/...``;
- anywhere else, or already relative: as given (an absolute path the user chose stays absolute).

Standard library only: the torch-free predict path uses it.
"""
from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Mapping, Optional, Union

CACHE_ENV = "SOFTENNET_CACHE"
PHANTOM_CACHE_LABEL = "<phantom cache>"

PathLike = Union[str, os.PathLike]

# a "/" that starts a path: at the start or after a space, quote, "=", "(", "[" or ",", and followed
# by a name character (not "runs/x", "1/2", "(W-1)/2", "https://" or the " / " of a formula)
_ABSOLUTE = re.compile(r"(?:^|(?<=[\s\"'=(\[,]))/(?=[\w.])")


def phantom_cache_root() -> Path:
    """Where rendered phantoms are cached: ``$SOFTENNET_CACHE``, else ``~/.cache/softennet/phantom``."""
    env = os.environ.get(CACHE_ENV)
    return Path(env).expanduser() if env else Path.home() / ".cache" / "softennet" / "phantom"


def _inside(path: Path, root: Path) -> Optional[Path]:
    """``path`` relative to ``root`` when it lies inside it (as written, or once symlinks are
    resolved), else None."""
    for p, r in ((path, root.absolute()), (path.resolve(), root.resolve())):
        try:
            return p.relative_to(r)
        except ValueError:
            continue
    return None


def _join(label: str, rel: Path) -> str:
    return label if rel == Path(".") else f"{label}/{rel.as_posix()}"


def portable_path(path: PathLike, base: Optional[PathLike] = None,
                  roots: Optional[Mapping[str, PathLike]] = None) -> str:
    """``path`` as a string that holds no absolute path of this machine where one can be avoided.

    Args:
        path: a file or folder (need not exist).
        base: the folder relative paths are taken from (default: the current working folder).
        roots: ``{label: folder}`` tried after ``base``, in order (default: the phantom cache as
            ``<phantom cache>``); a path inside one is written ``label/relative/part``.

    Returns:
        A POSIX-style string: relative to ``base``, ``label/...``, ``~/...``, or ``path`` as given.
    """
    given = Path(os.fspath(path))
    expanded = given.expanduser()
    if not expanded.is_absolute():
        return given.as_posix()
    base = Path(base) if base is not None else Path.cwd()
    rel = _inside(expanded, base) if base.resolve() != Path(base.anchor) else None  # "/" is no base
    if rel is not None:
        return rel.as_posix()
    named = {PHANTOM_CACHE_LABEL: phantom_cache_root()} if roots is None else roots
    for label, root in named.items():
        rel = _inside(expanded, Path(root).expanduser())
        if rel is not None:
            return _join(label, rel)
    rel = _inside(expanded, Path.home())
    if rel is not None:
        return _join("~", rel)
    return expanded.as_posix()


def holds_absolute_path(value) -> list[str]:
    """Every string in a JSON-like ``value`` (dicts, lists, strings) that is or contains an absolute
    path of this machine: one starting with ``/`` or naming the home folder. For tests and checks."""
    home = str(Path.home())
    found: list[str] = []

    def walk(v) -> None:
        if isinstance(v, dict):
            for item in v.values():
                walk(item)
        elif isinstance(v, (list, tuple)):
            for item in v:
                walk(item)
        elif isinstance(v, str) and ((home != "/" and home in v) or _ABSOLUTE.search(v)):
            found.append(v)

    walk(value)
    return found
