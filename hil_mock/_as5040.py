"""Private, vectorised AS5040 word builder for the plant.

Stand-in until ``protocol.as5040.encode(counts, **status) -> int`` exists; the layout
is DESIGN.md section 2: angle D9..D0 in bits 15..6, OCF b5, COF b4, LIN b3, MagINC b2,
MagDEC b1, even parity b0 (the XOR of all 16 bits is 0). The tests cross-check it
against ``protocol.as5040.encode`` when that module is present.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def encode_words(
    counts: NDArray[np.int64],
    ocf: NDArray[np.bool_],
    cof: NDArray[np.bool_],
    lin: NDArray[np.bool_],
    mag_inc: NDArray[np.bool_],
    mag_dec: NDArray[np.bool_],
) -> NDArray[np.uint16]:
    """Raw 16-bit AS5040 words (with even parity) for arrays of counts and status bits."""
    word = (counts.astype(np.uint16) & np.uint16(0x3FF)) << np.uint16(6)
    word |= ocf.astype(np.uint16) << np.uint16(5)
    word |= cof.astype(np.uint16) << np.uint16(4)
    word |= lin.astype(np.uint16) << np.uint16(3)
    word |= mag_inc.astype(np.uint16) << np.uint16(2)
    word |= mag_dec.astype(np.uint16) << np.uint16(1)
    word |= (np.bitwise_count(word) & np.uint8(1)).astype(np.uint16)
    return word
