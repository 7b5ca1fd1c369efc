"""Atomic file writes and the environment record of a run directory (no torch at import time)."""
from __future__ import annotations

import json
import os
import platform
import socket
import subprocess
import tempfile
from pathlib import Path
from typing import Any, Callable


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


def git_info(start: Path | None = None) -> dict:
    """Commit and dirty flag of the repository holding this package (or ``start``), if any."""
    here = Path(start or Path(__file__).resolve().parent)
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], cwd=here, capture_output=True, text=True,
                                timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=here,
                               capture_output=True, text=True, timeout=10).stdout.strip() != ""
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": dirty if commit else None}


def env_info(device: Any = None) -> dict:
    """Versions, host and device of this process: what ``env.json`` records."""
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
    try:
        import torch

        info["torch_threads"] = torch.get_num_threads()
        if device is not None and str(device).startswith("cuda"):
            info["device_name"] = torch.cuda.get_device_name(torch.device(device))
    except ImportError:
        pass
    return info
