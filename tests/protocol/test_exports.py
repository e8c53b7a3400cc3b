"""The derived artefacts: the docs page and the budget table (the DBC: test_dbc.py)."""

from __future__ import annotations

from pathlib import Path

from protocol import reference

DOCS = Path(__file__).resolve().parents[2] / "docs" / "protocol.md"


def test_docs_page_is_current() -> None:
    assert DOCS.read_text() == reference.render(), "run: fo protocol --docs docs/protocol.md"


def test_classic_budget_matches_design() -> None:
    rows = {name: (frames, hz) for name, frames, _, hz in reference.budget_rows()}
    frames, hz = rows["classic CAN 1 Mbit/s, fast path only"]
    # one SYNC, two feedback frames (words, motor counts) and one command frame per board
    assert frames == 19
    assert 395 <= hz <= 405  # docs/link.md, bus budget: 2495 us a cycle at worst-case stuffing
