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


def _atomic(path: Path, write: Callable[[str], None]) -> None:
    """Write through ``write(tmp_path)`` into a temp file beside ``path``, fsync, then rename over it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644 & ~_umask())  # mkstemp creates 0600; give run files ordinary permissions
        with open(tmp, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    def write(tmp: str) -> None:
        with open(tmp, "w") as fh:
            fh.write(text)

    _atomic(path, write)


def atomic_write_json(path: Path, data: Any) -> None:
    atomic_write_text(path, json.dumps(data, indent=2, sort_keys=True, default=str))


def atomic_torch_save(obj: Any, path: Path) -> None:
    import torch

    _atomic(path, lambda tmp: torch.save(obj, tmp))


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
