"""The harness's own files: atomic writes, the one JSON reader, the natural order of file names,
and the environment record of a run directory (no torch at import time).

One policy for a JSON file that exists but does not parse: every JSON file the harness writes goes
through :func:`atomic_write` (or, for sweep leases, a fully written temporary file hard-linked
into place), so a process that dies mid-write leaves the old file or none, never a torn one. A
corrupt file is therefore damage from outside and :func:`read_json` reports it
(:class:`CorruptFileError`, naming the file) instead of treating it as absent. JSON-lines logs are
the exception by design: they are appended to, so a crash can leave a partial last line, which
their readers skip.
"""
from __future__ import annotations

import errno
import json
import os
import platform
import re
import socket
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Callable, Optional, Union

from softennet.errors import DataError
from softennet.precision import cpu_features

_JSON_TYPES = {dict: "a JSON object", list: "a JSON array", str: "a JSON string", bool: "true or false",
               int: "a number", float: "a number", type(None): "null"}


class MissingFileError(DataError):
    """A file that must exist does not; the message names it and what it should hold."""


class CorruptFileError(DataError):
    """A file that exists but does not hold what it should (not valid JSON, or the wrong JSON type);
    the message names the file and what was expected."""


def read_json(path: Union[str, os.PathLike], what: str, *, required: bool = False,
              expect: Optional[type] = dict) -> Any:
    """The parsed content of the JSON file ``path``; ``None`` when it does not exist.

    Args:
        path: the file.
        what: what the file holds, for messages (``"phantom manifest"``, ``"run status"``).
        required: a missing file raises :class:`MissingFileError` instead of returning None.
        expect: the top-level JSON type required (``dict``: an object; ``None``: any).
    Raises:
        CorruptFileError: the file exists but is not valid JSON (or not UTF-8), or its top level is
            not ``expect``.
        DataError: the file exists but cannot be read (a folder, no permission).
    """
    path = Path(path)
    try:
        raw = path.read_bytes()
    except (FileNotFoundError, NotADirectoryError):
        if required:
            raise MissingFileError(f"{path}: {what} is missing") from None
        return None
    except OSError as exc:
        raise DataError(f"{path}: cannot read {what}: {exc.strerror or exc}") from None
    try:
        data = json.loads(raw)
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
        raise CorruptFileError(f"{path}: not valid JSON, expected {what} ({exc})") from None
    if expect is not None and not isinstance(data, expect):
        raise CorruptFileError(f"{path}: expected {_JSON_TYPES.get(expect, expect.__name__)} ({what}), "
                               f"got {_JSON_TYPES.get(type(data), type(data).__name__)}")
    return data


def natural_key(path: Union[str, os.PathLike]) -> list:
    """Sort key of a file name (the last component of ``path``) in natural order: runs of digits
    compare as numbers, the rest case-insensitively (``frame_2`` before ``frame_10``)."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", Path(path).name)]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def atomic_write(path: Path, write: Callable[[str], None], keep_suffix: bool = False) -> Path:
    """Write ``path`` through ``write(tmp_path)``: a temp file beside it, fsync, then rename over it,
    so readers see the old file or the whole new one. ``keep_suffix`` gives the temp file the same
    extension (writers such as OpenImageIO choose the format from it)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=path.suffix if keep_suffix else ".tmp",
                               dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp creates 0600; give outputs ordinary permissions
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_bytes(path: Path, data: bytes) -> Path:
    def write(tmp: str) -> None:
        with open(tmp, "wb") as fh:
            fh.write(data)

    return atomic_write(path, write)


def atomic_write_text(path: Path, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str))


def atomic_torch_save(obj: Any, path: Path) -> None:
    import torch

    atomic_write(path, lambda tmp: torch.save(obj, tmp))


_RENAME_EXCHANGE = 2  # linux/fs.h
_AT_FDCWD = -100


def _renameat2_exchange(a: str, b: str) -> bool:
    """Swap two paths in one step with Linux ``renameat2(RENAME_EXCHANGE)``; False where the call
    or the filesystem does not support it (NFS, other systems), an OSError for other failures."""
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        call = libc.renameat2
    except (OSError, AttributeError):
        return False
    call.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if call(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), _RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.ENOSYS, errno.EINVAL, errno.EOPNOTSUPP):
        return False  # no such call, or a filesystem without exchange
    raise OSError(err, os.strerror(err), a)


def exchange_dirs(a: Union[str, os.PathLike], b: Union[str, os.PathLike]) -> None:
    """Swap the folders ``a`` and ``b`` (both must exist): afterwards ``b`` holds what ``a`` held and
    ``a`` the old ``b``. One atomic step where the filesystem can (readers of ``b`` see the old
    folder or the new one, never none); elsewhere three renames, with a moment in which ``b`` is
    missing."""
    a, b = os.fspath(a), os.fspath(b)
    if _renameat2_exchange(a, b):
        return
    parked = f"{b}.old-{os.getpid()}"
    os.rename(b, parked)
    try:
        os.rename(a, b)
    except BaseException:
        os.rename(parked, b)
        raise
    os.rename(parked, a)


def append_jsonl(path: Path, record: dict) -> None:
    """Append one JSON line and flush it to disk (a crash loses at most the line being written)."""
    with open(path, "a") as fh:
        fh.write(json.dumps(record, sort_keys=True, default=float) + "\n")
        fh.flush()
        os.fsync(fh.fileno())


def truncate_jsonl(path: Path, n_lines: int) -> None:
    """Keep the first ``n_lines`` lines of a JSON-lines file (used when resuming from a checkpoint)."""
    path = Path(path)
    if not path.exists():
        return
    lines = path.read_text().splitlines(keepends=True)
    if len(lines) > n_lines:
        atomic_write_text(path, "".join(lines[:n_lines]))


OUTPUT_DIRS = ("reports", "runs")  # folders of the repository the harness writes results into


def git_info(start: Path | None = None) -> dict:
    """Commit and dirty flag of the repository holding this package (or ``start``), if any.

    Dirty means a tracked file differs from the commit, outside :data:`OUTPUT_DIRS`: what the
    harness itself writes there (``reproduce`` rewrites ``reports/...`` while its runs train) does
    not make the code that trained them uncommitted."""
    here = Path(start or Path(__file__).resolve().parent)
    outside_outputs = [":/"] + [f":(top,exclude){d}" for d in OUTPUT_DIRS]
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", *outside_outputs],
                               cwd=here, capture_output=True, text=True, timeout=10).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty if commit else None}


def env_info(device: Any = None, precision: Optional[dict] = None) -> dict:
    """Versions, host and device of this process: what ``env.json`` records.

    Also ``torch_threads`` (torch's CPU thread count), ``cpu_features`` (the instruction sets that
    matter for numerics, :func:`softennet.precision.cpu_features`) and, when given, ``precision``
    (the run's resolved training precision: ``name``, ``requested``, ``reason``).
    """
    import importlib.metadata as md

    versions = {}
    for pkg in ("softennet", "torch", "torchvision", "kornia", "numpy", "onnx", "onnxruntime", "OpenImageIO"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            versions[pkg] = None
    info = {"git": git_info(), "python": platform.python_version(), "platform": platform.platform(),
            "host": socket.gethostname(), "cpu_count": os.cpu_count(), "versions": versions,
            "device": str(device) if device is not None else None}
    if precision is not None:
        info["precision"] = dict(precision)

    info["cpu_features"] = cpu_features()
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        if device is not None and str(device).startswith("cuda"):
            info["device_name"] = torch.cuda.get_device_name(torch.device(device))
    except ImportError:
        pass
    return info
