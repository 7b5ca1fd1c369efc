"""What a run's numbers depend on beyond its configuration: the code and the data (no torch here).

A run id hashes the configuration only (:func:`softennet.config.config_hash`). Beside it, each run
records in ``<run_dir>/fingerprint.json`` (:func:`write_run_fingerprint`, called by ``train``):

- ``code``: :func:`code_digest` of the modules that can change a result (:data:`CODE_DEPENDENCIES`:
  the networks, losses, geometry, data path, metrics, the trainer, the configuration and its
  defaults; not the CLI, sweeps, reports, export, docs), plus the git ``commit`` and ``dirty`` flag;
- ``data``: :func:`data_fingerprint` of the data it trained and was evaluated on;
- ``resumed``: the ``{code, data}`` digests of later attempts that resumed the first one's
  checkpoint under other code or data (a run resumed after an edit mixes two versions of the code).

A finished run whose record differs from the current code or data is *stale*
(:mod:`softennet.sweep.stale`; docs/runs.md says why the digests stay beside the id).

The code digest is computed from the syntax, not the text: each module is parsed with :mod:`ast`,
docstrings are dropped (comments never reach the tree) and the tree is written out in a canonical
form that leaves out empty fields, so a comment, a docstring, blank lines or a Python upgrade that
only adds AST fields do not change it. The phantom renderer (``data/phantom``) is left out: rendered
data sets are cached by their options and ``RENDER_VERSION``, which the data fingerprint holds, so a
change to the renderer reaches a run only through a bumped ``RENDER_VERSION``.

Data fingerprints (``{"kind", "digest", ...}``):

- ``phantom`` (no ``data.root``): the render options' hash, which includes ``RENDER_VERSION``;
- ``video`` (a ``frames`` root that is a video file): the frame cache's key (resolved path, size,
  mtime, frame range, decoder version: :func:`softennet.data.video.cache_key`);
- ``folder``: sha256 over the relative names and sizes of the data files under the folder (frames,
  depth maps, videos, ``.txt`` camera and pose files, ``manifest.json``; hidden files skipped).
  Moving the folder keeps it (``data.root`` is not part of the id either); another data set under
  the same path changes it. It is cached in ``<cache root>/fingerprints/`` and recomputed when the
  modification time of any folder under the root changes (files added, removed or renamed); a file
  rewritten in place with the same name is not noticed until then.
"""
from __future__ import annotations

import ast
import functools
import hashlib
import os
from pathlib import Path
from typing import Any, Optional, Union

from softennet.data import video
from softennet.data.phantom.options import RENDER_VERSION, options_from_config, options_hash
from softennet.errors import DataError
from softennet.paths import phantom_cache_root
from softennet.runfiles import atomic_write_json, git_info, read_json

PACKAGE_ROOT = Path(__file__).resolve().parent
FINGERPRINT_FILE = "fingerprint.json"
DIGEST_LENGTH = 16

# paths relative to the package root; a folder means every source file below it (CODE_SUFFIXES)
CODE_DEPENDENCIES = (
    "nets", "geometry", "data", "losses.py", "evaluation/metrics.py", "metric_registry.py", "training/train.py",
    "checkpoint.py", "config.py", "evaluation/run_eval.py", "evaluation/frames_csv.py", "training/pseudo.py",
    "registry.py", "evaluation/reductions.py", "device.py",
)
# Python is digested by its syntax; any other source (a C++ kernel) by its bytes
CODE_SUFFIXES = (".py", ".cpp")
CODE_EXCLUDED = ("data/phantom",)  # covered by RENDER_VERSION in the data fingerprint

DATA_SUFFIXES = frozenset((".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".txt", ".json",
                           ".mp4", ".avi", ".mov", ".mkv", ".webm", ".mpg", ".mpeg", ".m4v", ".wmv"))


# ---------------------------------------------------------------------------------------------
# code


def _strip_docstrings(tree: ast.AST) -> ast.AST:
    for node in ast.walk(tree):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            if body and isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                    and isinstance(body[0].value.value, str):
                node.body = body[1:]
    return tree


def _canonical(node: Any) -> str:
    """A text form of an AST that leaves out None and empty fields (stable across Python versions
    that add optional fields) and every position attribute."""
    if isinstance(node, ast.AST):
        parts = []
        for name in node._fields:
            value = getattr(node, name, None)
            if value is None or (isinstance(value, list) and not value):
                continue
            parts.append(f"{name}={_canonical(value)}")
        return f"{type(node).__name__}({','.join(parts)})"
    if isinstance(node, list):
        return "[" + ",".join(_canonical(item) for item in node) + "]"
    return repr(node)


def source_digest(source: str, filename: str = "<source>") -> str:
    """sha256 hex of the syntax of one Python module (comments, docstrings and layout ignored).

    Raises :class:`DataError` naming ``filename`` when it does not parse."""
    try:
        tree = ast.parse(source, filename=filename)
    except SyntaxError as exc:
        raise DataError(f"{filename}: cannot compute the code digest: {exc}") from None
    return hashlib.sha256(_canonical(_strip_docstrings(tree)).encode()).hexdigest()


def code_files(root: Union[str, Path, None] = None) -> list[Path]:
    """The modules :func:`code_digest` reads, relative to the package ``root``, sorted."""
    root = Path(root) if root is not None else PACKAGE_ROOT
    files = []
    for dep in CODE_DEPENDENCIES:
        path = root / dep
        if path.is_dir():
            files += [p for p in path.rglob("*") if p.suffix in CODE_SUFFIXES
                      and not any(p.relative_to(root).as_posix().startswith(ex + "/") for ex in CODE_EXCLUDED)]
        elif path.is_file():
            files.append(path)
        else:
            raise DataError(f"{path}: listed in softennet.fingerprint.CODE_DEPENDENCIES but missing")
    return sorted((p.relative_to(root) for p in files), key=lambda p: p.as_posix())


@functools.lru_cache(maxsize=8)
def _code_digest(root: Path, stamp: tuple) -> str:
    h = hashlib.sha256()
    for rel in code_files(root):
        h.update(rel.as_posix().encode() + b"\0")
        path = root / rel
        digest = (source_digest(path.read_text(encoding="utf-8"), str(path)) if rel.suffix == ".py"
                  else hashlib.sha256(path.read_bytes()).hexdigest())
        h.update(digest.encode() + b"\n")
    return h.hexdigest()[:DIGEST_LENGTH]


def code_digest(root: Union[str, Path, None] = None) -> str:
    """16 hex digits over the syntax of :data:`CODE_DEPENDENCIES` under the package ``root``
    (default: this package). Recomputed when a file's size or mtime changes."""
    root = (Path(root) if root is not None else PACKAGE_ROOT).resolve()
    stamp = tuple((rel.as_posix(), (root / rel).stat().st_mtime_ns, (root / rel).stat().st_size)
                  for rel in code_files(root))
    return _code_digest(root, stamp)


def code_fingerprint(root: Union[str, Path, None] = None) -> dict:
    """``{"digest", "commit", "dirty"}`` of the code under ``root`` (default: this package)."""
    root = Path(root) if root is not None else PACKAGE_ROOT
    git = git_info(root)
    return {"digest": code_digest(root), "commit": git.get("commit"), "dirty": git.get("dirty")}


# ---------------------------------------------------------------------------------------------
# data


def _cache_root(data_cfg) -> Path:
    return Path(data_cfg.cache_dir).expanduser() if data_cfg.cache_dir else phantom_cache_root()


def _dir_stamps(root: Path) -> dict[str, int]:
    """``{relative folder: mtime_ns}`` of ``root`` and every non-hidden folder below it."""
    stamps = {}
    for folder, dirs, _ in os.walk(root):
        dirs[:] = sorted(d for d in dirs if not d.startswith("."))
        stamps[Path(folder).relative_to(root).as_posix()] = os.stat(folder).st_mtime_ns
    return stamps


def _folder_digest(root: Path) -> tuple[str, int, int]:
    """(digest, files, bytes) over the relative names and sizes of the data files under ``root``."""
    entries = []
    for folder, dirs, files in os.walk(root):
        dirs[:] = [d for d in dirs if not d.startswith(".")]
        for name in files:
            if name.startswith(".") or Path(name).suffix.lower() not in DATA_SUFFIXES:
                continue
            path = Path(folder) / name
            entries.append((path.relative_to(root).as_posix(), path.stat().st_size))
    entries.sort()
    blob = "\n".join(f"{name}\t{size}" for name, size in entries)
    return hashlib.sha256(blob.encode()).hexdigest()[:DIGEST_LENGTH], len(entries), sum(s for _, s in entries)


def folder_fingerprint(root: Union[str, Path], cache_root: Union[str, Path, None] = None) -> dict:
    """``{"kind": "folder", "digest", "files", "bytes"}`` of a data folder, cached under
    ``cache_root/fingerprints/`` (see the module docstring for when it is recomputed)."""
    root = Path(root).expanduser().resolve()
    if not root.is_dir():
        raise DataError(f"{root}: data folder does not exist")
    stamps = _dir_stamps(root)
    cache = None
    if cache_root is not None:
        key = hashlib.sha256(str(root).encode()).hexdigest()[:DIGEST_LENGTH]
        cache = Path(cache_root) / "fingerprints" / f"{key}.json"
        try:
            cached = read_json(cache, "data fingerprint cache")
        except DataError:
            cached = None  # a damaged cache entry is recomputed, never trusted
        if cached and cached.get("root") == str(root) and cached.get("dirs") == stamps:
            return {"kind": "folder", "digest": cached["digest"], "files": cached["files"], "bytes": cached["bytes"]}
    digest, n_files, n_bytes = _folder_digest(root)
    if not n_files:
        raise DataError(f"{root}: no data files in the folder (expected frames, depth maps or videos)")
    if cache is not None:
        try:
            atomic_write_json(cache, {"root": str(root), "dirs": stamps, "digest": digest, "files": n_files,
                                      "bytes": n_bytes})
        except OSError:
            pass  # a read-only cache only costs the walk next time
    return {"kind": "folder", "digest": digest, "files": n_files, "bytes": n_bytes}


def data_fingerprint(data_cfg) -> dict:
    """The fingerprint of the data a ``DataConfig`` reads (see the module docstring); a
    :class:`DataError` naming the path when it cannot be read."""
    if data_cfg.root is None:
        if data_cfg.dataset != "phantom":
            raise DataError(f"data.root: not set for dataset {data_cfg.dataset}")

        options = options_from_config(data_cfg.phantom)
        return {"kind": "phantom", "digest": options_hash(options), "render_version": RENDER_VERSION}
    root = Path(data_cfg.root).expanduser()

    if video.is_video(root):
        start, stop = data_cfg.frame_range or (0, None)
        return {"kind": "video", "digest": video.cache_key(root, start, stop), "name": root.name}
    return folder_fingerprint(root, _cache_root(data_cfg))


# ---------------------------------------------------------------------------------------------
# the run's record


def run_fingerprint(cfg, code_root: Union[str, Path, None] = None) -> dict:
    """``{"code": code_fingerprint(), "data": data_fingerprint(cfg.data)}`` for a Config."""
    return {"code": code_fingerprint(code_root), "data": data_fingerprint(cfg.data)}


def read_run_fingerprint(run_dir: Union[str, Path]) -> Optional[dict]:
    """``fingerprint.json`` of a run, or None (a run trained before fingerprints were recorded)."""
    return read_json(Path(run_dir) / FINGERPRINT_FILE, "run fingerprint")


def _digests(fp: dict) -> dict:
    return {"code": (fp.get("code") or {}).get("digest"), "data": (fp.get("data") or {}).get("digest")}


def write_run_fingerprint(run_dir: Union[str, Path], current: dict, resuming: bool = True) -> Optional[str]:
    """Record ``current`` (a :func:`run_fingerprint`) for the attempt starting in ``run_dir``.

    An attempt that starts from scratch (``resuming`` False: no checkpoint to resume) writes a new
    record. One that resumes keeps the record of the attempt that started the weights, and adds
    its own digests to ``resumed`` when they differ (so the run counts as stale against either
    version); it then returns a one-line warning for ``log.txt``, else None."""
    path = Path(run_dir) / FINGERPRINT_FILE
    recorded = read_run_fingerprint(run_dir) if resuming else None
    if recorded is None:
        atomic_write_json(path, {**current, "resumed": []})
        return None
    now, first = _digests(current), _digests(recorded)
    seen = [first] + [_digests(r) for r in recorded.get("resumed", [])]
    if now in seen:
        return None
    atomic_write_json(path, {**recorded, "resumed": [*recorded.get("resumed", []), current]})
    changed = [k for k in ("code", "data") if now[k] != first[k]]
    return (f"resumed under other {' and '.join(changed)} than the first attempt "
            f"({', '.join(f'{k} {first[k]} -> {now[k]}' for k in changed)}): the finished run will count as stale")


__all__ = ["CODE_DEPENDENCIES", "FINGERPRINT_FILE", "code_digest", "code_fingerprint", "code_files",
           "data_fingerprint", "folder_fingerprint", "read_run_fingerprint", "run_fingerprint", "source_digest",
           "write_run_fingerprint"]
