"""Whether a process of the stack still runs (bringup scripts waiting for a node watch its process too)."""

from __future__ import annotations

from pathlib import Path


def running(pid: int) -> bool:
    """Whether process ``pid`` still runs (Linux ``/proc``); a zombie (exited, not yet reaped) is gone."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False
