"""The exception tree of the whole stack (one root, drawn here and in fo_firmware_host.errors).

    FOError                      root: everything the stack raises on purpose
    +-- ProtocolError            the wire
    |   +-- LocalProtocolError   we built something invalid (API misuse)
    |   +-- RemoteProtocolError  the peer sent something invalid
    |       +-- SchemaMismatch   peer runs a different schema fingerprint
    +-- FileFormatError          a user file (table, calibration, plant, config) is refused
    +-- LinkURLError             a malformed link URL
    +-- HostError                the host stack: its tree is drawn in fo_firmware_host.errors
    +-- FaultSpecError           hil_mock.faults: a fault spec (string or file) is malformed
    +-- EmulatorError            hil_mock.server: the emulator cannot serve (pty, timerfd, CAN)
    +-- ControlError             hil_mock.control: a bad request on the emulator's control socket
    +-- CalibrateError           tools.calibrate: `fo calibrate` cannot do what it was asked
    +-- DemoError                tools.demo: a demo process did not start or answer
    +-- EmulateError             tools.emulate: `fo emulate` options it cannot serve
    +-- SolveError               tools.solve: a `fo solve` request that cannot be served
    +-- TableSolveError          tools.solve_table: cluster unreachable, worker pool died

The classes live beside the code that raises them where moving them would only
add imports (hil_mock may import protocol alone, so its errors derive from
FOError directly); tests/host/test_error_tree.py checks that every FOError
subclass is drawn here or in fo_firmware_host.errors, under its real parent.
Messages are one line and name the file, board or axis concerned.
"""

from __future__ import annotations


class FOError(Exception):
    """Root of every error the Formable Object stack raises deliberately."""


class ProtocolError(FOError):
    """Something is wrong on the wire."""


class LocalProtocolError(ProtocolError):
    """We tried to build or send something the protocol does not allow."""


class RemoteProtocolError(ProtocolError):
    """The peer sent something the protocol does not allow."""


class SchemaMismatch(RemoteProtocolError):
    """The peer speaks a different schema (fingerprint differs)."""


class FileFormatError(FOError):
    """A file the user keeps is corrupt, of the wrong version, or does not match."""

    def __init__(self, path: object, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


class LinkURLError(FOError):
    """A link URL could not be parsed."""
