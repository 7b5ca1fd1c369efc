"""Atomic writes for report outputs (the package's one implementation lives in softennet.runfiles)."""
from softennet.runfiles import atomic_write_bytes, atomic_write_text

__all__ = ["atomic_write_bytes", "atomic_write_text"]
