"""Host-side errors: transport faults and board refusals, each naming the board (and axis).

    FOError (protocol.errors)
    +-- HostError                 the host stack
        +-- LinkError             the link to the module
        |   +-- LinkLost          the port or bus went away, or its reader died
        |   +-- LinkTimeout       nothing arrived before a deadline
        +-- BoardError            one board (``node``, optional ``axis``)
        |   +-- BoardRefused      wrong firmware version or axis count
        |   |   +-- BoardSchemaMismatch  wrong schema fingerprint (also a SchemaMismatch)
        |   +-- BoardMissing      expected but never heard (or silent too long)
        |   +-- BoardTimeout      a board did not answer a request in time
        |   +-- BoardStateError   a board is not in the state an operation needs
        |   +-- ParamRefused      the board answered a parameter request with an error code
        |   +-- FeedbackMissing   calibration.session_io: feedback missing too many SYNCs
        |   +-- BoardFaulted      calibration.session_io: a stopping fault, reboot or silence
        +-- CalibrationAborted    calibration.session_io: the operator or a signal stopped it
        +-- MissingExtra          an optional part of the install (pip extra) is missing
        +-- FKError               kinematics.fk: no closed pose for these actuated angles
        +-- IKError               kinematics.ik: no closed pose within the limits
        +-- DaemonError           daemon.service: the daemon cannot start
        +-- TransitionRefused     daemon.state: an event the state table does not allow
        +-- ApiError              daemon.api: a request refused with a code and a message
        +-- ApiServerError        daemon.server: the API server cannot start (socket, group)
        +-- TapError              daemon.tap: the frame tap cannot start (log file, socket)
        +-- ClientError           daemon.client: the daemon unreachable, or the connection broke
        +-- EmulatorProcessError  emulated: an `fo emulate` process did not start or print its link
        +-- WriteError            files: a file could not be written atomically (also an OSError)

Messages are one line and name the board (node and serial number when known).
"""

from __future__ import annotations

from protocol.errors import FOError, SchemaMismatch


class HostError(FOError):
    """Root of the host stack's errors."""


class LinkError(HostError):
    """The link to the motor module failed."""


class LinkLost(LinkError):
    """The port or bus disappeared, or the reader task died: motion must stop."""


class LinkTimeout(LinkError):
    """Nothing arrived from the module before a deadline."""


class BoardError(HostError):
    """An error that concerns one board (and possibly one of its axes)."""

    def __init__(self, node: int, message: str, *, axis: int | None = None) -> None:
        where = f"board {node}" + (f" axis {axis}" if axis is not None else "")
        super().__init__(f"{where}: {message}")
        self.node = node
        self.axis = axis


class BoardRefused(BoardError):
    """The board is not one this host can drive (schema fingerprint, firmware, axes)."""


class BoardMissing(BoardError):
    """An expected board was never heard, or has been silent too long."""


class BoardTimeout(BoardError):
    """A board did not answer a request before its deadline."""


class BoardStateError(BoardError):
    """A board is not in the state the operation needs."""


class ParamRefused(BoardError):
    """A board refused a parameter read or write; ``error`` is its ParamError code."""

    def __init__(self, node: int, param: str, error: object, *, axis: int | None = None) -> None:
        name = getattr(error, "name", str(error))
        super().__init__(node, f"parameter {param} refused: {name}", axis=axis)
        self.param = param
        self.error = error


class BoardSchemaMismatch(BoardRefused, SchemaMismatch):
    """The board runs firmware built with a different schema fingerprint."""


class MissingExtra(HostError):
    """A command needs an optional part of the install (a pip extra) that is not installed."""

    def __init__(self, module: str, extra: str) -> None:
        super().__init__(f"{module} is not installed: this needs the [{extra}] extra "
                         f"(pip install 'formable-object[{extra}]')")
        self.module = module
        self.extra = extra
