"""The compliant render in real time: `fo emulate --realtime` and `fo daemon --realtime` as
processes over a pty, the daemon's `render` API, a press through the emulator's control
socket (tools.touch.RealtimeRig; bench/compliance.py --realtime measures the figures).

Short and tolerant (a loaded 2-core machine runs late): it judges states and a wide force
band, not timings. It judges the node the object yields at (the renderer's followed node),
not the contact solver's own pick, which flickers between an edge node and its neighbours
under real-time noise (56-66 % of the held samples on node 1, three runs beside a CPU hog).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from fo_firmware_host.compliance.statics import NodeStatics
from tools.touch import RealtimeRig

pytestmark = pytest.mark.timeout(150)

PRESS_N = 0.6
NODE = 1


def test_render_over_a_pty_finds_the_pressed_node_and_its_force(
        tmp_path: Path, dome: tuple[np.ndarray, NodeStatics]) -> None:
    rig = RealtimeRig(tmp_path)
    try:
        rig.start()
        st = rig.render(dome[0], 300.0)
        assert st["render"]["tared_at_rest"], st["render"]
        rig.finger(f"press node={NODE} force={PRESS_N:g} ramp=0.5")
        # (truth N, the node the object yields at, its press N): the renderer's followed
        # node, not the contact solver's own pick, which flickers between neighbours
        rows: list[tuple[float, int | None, float]] = []
        held = rows
        while len(rows) < 600 and len(held) < 100:  # bounded: a few ms per pair
            truth, st = rig.sample()
            render = st.get("render") or {}
            rows.append((truth["force_norm_N"], render.get("node"), render.get("press_N", 0.0)))
            held = [r for r in rows if r[0] >= PRESS_N - 1e-9]  # the ramp is over
        st = rig.status()
        assert st["state"] == "enabled", (st["state"], st.get("reason"))
        assert not st["render"]["fault"], st["render"]
        assert len(held) >= 20, rows[-5:]
        on_node = [r for r in held if r[1] == NODE]
        assert len(on_node) >= 0.8 * len(held), held[-10:]  # the right node, mostly
        force = float(np.median([r[2] for r in on_node]))
        assert 0.3 <= force <= 1.2, force  # a wide band around the 0.6 N press
    finally:
        rig.close()
