"""A non-finite setpoint never reaches the wire: the encoder refuses it naming board and axis."""

from __future__ import annotations

import math

import pytest

from protocol import codec
from protocol.errors import LocalProtocolError
from protocol.schema import AxisMode, Command, CommandSetpoints


@pytest.mark.parametrize("bad", [math.inf, -math.inf, math.nan])
def test_hot_path_encoder_names_board_and_axis(bad: float) -> None:
    encode = codec.encoder(Command)
    modes = (AxisMode.CURRENT,) * 4
    with pytest.raises(LocalProtocolError, match=r"board 3: setpoints\[2\] \(axis 2"):
        encode(3, 0, modes, (0.1, 0.0, bad, 0.0))
    with pytest.raises(LocalProtocolError, match=r"board 5: setpoints\[0\]"):
        codec.encoder(CommandSetpoints)(5, (bad, 0.0, 0.0, 0.0))


def test_message_encoder_names_board_and_axis() -> None:
    message = Command(node=2, seq=1, modes=(AxisMode.CURRENT,) * 2, setpoints=(0.0, math.inf))
    with pytest.raises(LocalProtocolError, match=r"Command for board 2: setpoints\[1\]"):
        codec.encode(message)


def test_finite_out_of_range_still_says_it_does_not_fit() -> None:
    with pytest.raises(LocalProtocolError, match="does not fit"):
        codec.encoder(CommandSetpoints)(5, (1e9, 0.0, 0.0, 0.0))
