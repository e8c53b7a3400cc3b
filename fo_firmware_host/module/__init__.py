"""The pure module core under :class:`~fo_firmware_host.session.ModuleSession` (docs/link.md).

| module | what |
|---|---|
| ``values`` | commands, feedback, cycle results, board views, events (values) |
| ``core`` | :class:`ModuleCore`: ``receive(t, record)``, board lifecycle, SYNC slots into cycles, parameter replies, command numbering |
| ``arrays`` | :class:`FeedbackArrays`: a cycle result into per-axis arrays (words, counts, validity, unwrapped motor counts, staleness, module time) |
| ``health`` | :func:`board_health`: the verdict per board (ok / warning / stopping / silent / rebooted) |
"""
