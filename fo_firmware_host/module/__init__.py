"""The pure module core under :class:`~fo_firmware_host.session.ModuleSession` (docs/link.md).

- ``values``: commands, feedback, cycle results, board views, events.
- ``core``: :class:`~fo_firmware_host.module.core.ModuleCore`, fed ``receive(t, record)``:
  board lifecycle, SYNC slots into cycles, parameter replies, command numbering.
- ``arrays``: :class:`~fo_firmware_host.module.arrays.FeedbackArrays`, a cycle result into
  per-axis arrays (words, validity, unwrapped motor counts, staleness, module time).
- ``health``: :func:`~fo_firmware_host.module.health.board_health`, the verdict per board
  (ok / warning / stopping / silent / rebooted).
"""
