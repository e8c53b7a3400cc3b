"""The one link-URL parser."""

from __future__ import annotations

import pytest

from protocol.errors import LinkURLError
from protocol.link_url import CanLink, EmuLink, SerialLink, parse_link


def test_good_urls() -> None:
    assert parse_link("serial:///dev/ttyACM0?baud=2000000") == SerialLink("/dev/ttyACM0", 2_000_000)
    assert parse_link("serial:///dev/pts/3") == SerialLink("/dev/pts/3")
    assert parse_link("can://virtual/fo") == CanLink("virtual", "fo")
    fd = parse_link("can://socketcan/can0?bitrate=500000&fd=1&data_bitrate=2000000")
    assert fd == CanLink("socketcan", "can0", 500_000, True, 2_000_000)
    emu = parse_link("emu://?boards=3&axes=2&seed=9&faults=drop:0.01")
    assert emu == EmuLink(3, 2, 9, {"faults": "drop:0.01"})
    assert parse_link("emu://") == EmuLink()


@pytest.mark.parametrize(
    ("url", "names"),
    [
        ("http://x", "scheme"),
        ("serial://dev/tty", "absolute"),
        ("serial:///dev/ttyS0?baud=fast", "baud"),
        ("serial:///dev/ttyS0?parity=E", "parity"),
        ("can://virtual/", "channel"),
        ("can:///x", "interface"),
        ("can://virtual/fo?bitrate=5", "bitrate"),
        ("can://virtual/fo?fd=maybe", "fd"),
        ("emu://?boards=0", "boards"),
        ("emu://?colour=red", "colour"),
        ("emu://host", "query"),
    ],
)
def test_bad_urls_name_the_bad_part(url: str, names: str) -> None:
    with pytest.raises(LinkURLError, match=names):
        parse_link(url)


def test_urls_print_back() -> None:
    for url in ("serial:///dev/ttyACM0?baud=115200", "can://virtual/fo?bitrate=1000000"):
        assert parse_link(parse_link(url).url()) == parse_link(url)


@pytest.mark.parametrize(
    ("url", "names"),
    [
        ("emu://?seed=1&seed=2", "'seed' given more than once"),
        ("serial:///dev/ttyS0?baud=9600&baud=9600", "'baud' given more than once"),
        ("emu://?realtime=yes", "realtime='yes'"),
        ("emu://?realtime=", "realtime=''"),
        ("can://virtual/fo?fd=true", "fd='true'"),
        ("emu://?sync_hz=nan", "sync_hz=nan"),
        ("emu://?sync_hz=1e9", "sync_hz=1e9"),
        ("emu://?sync_hz=fast", "sync_hz='fast'"),
        ("emu://?bitrate=5", "bitrate=5"),
        ("emu://?link=usb", "link='usb'"),
        ("emu://?faults=", "faults= is empty"),
        ("emu://?seed=-1", "seed=-1"),
        ("emu://?seed=", "seed=''"),
    ],
)
def test_repeated_or_unparseable_options_are_refused(url: str, names: str) -> None:
    with pytest.raises(LinkURLError, match=names.replace("?", r"\?")) as info:
        parse_link(url)
    assert "\n" not in str(info.value)


def test_good_emu_options_pass_through_as_strings() -> None:
    spec = parse_link("emu://?seed=3&realtime=1&sync_hz=500&link=fd&bitrate=500000")
    assert isinstance(spec, EmuLink)
    assert spec.options == {"realtime": "1", "sync_hz": "500", "link": "fd", "bitrate": "500000"}
    assert parse_link("emu://?sync_hz=0") == EmuLink(options={"sync_hz": "0"})
