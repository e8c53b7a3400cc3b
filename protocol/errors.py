"""The exception tree of the whole stack (one root, drawn here).

    FOError                      root: everything the stack raises on purpose
    +-- ProtocolError            the wire
    |   +-- LocalProtocolError   we built something invalid (API misuse)
    |   +-- RemoteProtocolError  the peer sent something invalid
    |       +-- SchemaMismatch   peer runs a different schema fingerprint
    +-- FileFormatError          a user file (table, calibration, plant, config) is refused
    +-- LinkURLError             a malformed link URL

Host-side errors (transport faults naming board and axis) derive from FOError
in ``fo_firmware_host.errors``. Messages are one line and name the file,
board or axis concerned.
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
