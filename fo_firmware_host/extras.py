"""Optional parts of the install (pip extras), and the one-line error when one is missing.

    plot     matplotlib: pictures (``fo solve ... --plot``, the demo's picture)
    cluster  dask[distributed]: ``fo solve table --scheduler tcp://...``
    scipy    scipy: the FK bounded fallback and the SLSQP solver baseline
    parquet  pyarrow: ``fo telemetry --export *.parquet``
    web      aiohttp: ``fo daemon --web`` (the live page and the WebSocket API)

The core (link, control, daemon, calibration, IK with casadi) needs none of them.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from fo_firmware_host.errors import MissingExtra


@contextmanager
def requires_extra(extra: str) -> Iterator[None]:
    """Imports inside this block come with the pip extra ``extra``; a missing one raises
    :class:`MissingExtra` naming the module and the extra (one line, no traceback)."""
    try:
        yield
    except ModuleNotFoundError as exc:
        raise MissingExtra(exc.name or str(exc), extra) from exc
