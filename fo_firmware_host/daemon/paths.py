"""Where the daemon's API socket lives by default (light: the `fo ctl` client needs only this)."""

from __future__ import annotations

import os
from pathlib import Path


def default_socket_path() -> Path:
    """``$FO_SOCKET``, else ``$XDG_RUNTIME_DIR/fo/daemon.sock``, else ``/tmp/fo-<uid>/...``."""
    env = os.environ.get("FO_SOCKET")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    if runtime:
        return Path(runtime) / "fo" / "daemon.sock"
    return Path(f"/tmp/fo-{os.getuid()}") / "daemon.sock"
