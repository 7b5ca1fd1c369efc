"""The sweep layer's errors (no other sweep module), so that any of them can raise one."""
from __future__ import annotations

from softennet.errors import UserError


class SweepError(UserError, ValueError):
    """A sweep spec that cannot be used; the message names the file, the key path and the expectation."""
