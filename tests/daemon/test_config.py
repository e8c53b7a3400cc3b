"""Daemon config: defaults, the example file, and one-line refusals naming the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from fo_firmware_host.daemon.config import (
    DaemonConfig,
    default_socket_path,
    load_config,
)
from protocol.errors import FileFormatError
from protocol.schema import CLASSIC_SYNC_HZ

EXAMPLE = Path(__file__).parents[2] / "fo_firmware_host" / "data" / "daemon.example.toml"


def write(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "daemon.toml"
    p.write_text(text)
    return p


def test_empty_file_gives_defaults(tmp_path: Path) -> None:
    cfg = load_config(write(tmp_path, ""))
    assert cfg.link == "emu://"
    assert cfg.module.n_axes == 24 and cfg.module.nodes == (1, 2, 3, 4, 5, 6)
    assert list(cfg.module.axes_of(3)) == [8, 9, 10, 11]
    assert cfg.calibration is None
    assert cfg.tables == tmp_path.resolve() / "tables"
    assert cfg.telemetry.directory == tmp_path.resolve() / "telemetry"
    assert cfg.api.mode == 0o660 and cfg.api.tcp is None
    assert cfg.api.socket == default_socket_path()
    assert cfg.limits.joint_rad == pytest.approx(0.436)
    assert cfg.control.rate_hz == 1000.0
    assert cfg.source == tmp_path / "daemon.toml"


def test_example_file_loads() -> None:
    cfg = load_config(EXAMPLE)
    assert cfg.link.startswith("serial://")
    assert cfg.api.socket == Path("/run/fo/daemon.sock")
    assert cfg.api.mode == 0o660


def test_full_file(tmp_path: Path) -> None:
    (tmp_path / "tok").write_text("0123456789abcdef0123\n")
    cfg = load_config(write(tmp_path, """
version = 1
link = "emu://?boards=6&axes=4&seed=3"
calibration = "cal.toml"
tables = "/srv/tables"
table = "paper.fot"
[module]
boards = 6
axes_per_board = 4
[limits]
joint_rad = 0.4
velocity_rad_s = 1.5
[control]
rate_hz = 500
silent_board_cycles = 10
[api]
socket = "run/fo.sock"
mode = 0o600
client_queue = 64
[api.tcp]
host = "::1"
port = 7000
token_file = "tok"
[telemetry]
enabled = false
chunk_cycles = 1000
"""))
    assert cfg.calibration == tmp_path.resolve() / "cal.toml"
    assert cfg.tables == Path("/srv/tables") and cfg.table == "paper.fot"
    assert cfg.limits.joint_rad == 0.4 and cfg.limits.velocity_rad_s == 1.5
    assert cfg.control.rate_hz == 500.0
    assert cfg.api.socket == tmp_path.resolve() / "run" / "fo.sock"
    assert cfg.api.mode == 0o600 and cfg.api.client_queue == 64
    assert cfg.api.tcp is not None and cfg.api.tcp.token == "0123456789abcdef0123"
    assert "0123456789" not in repr(cfg)  # the token is not printed
    assert not cfg.telemetry.enabled and cfg.telemetry.chunk_cycles == 1000


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("link = ", "not valid TOML"),
        ("version = 2", "version: 2 is not supported"),
        ("lnk = 'emu://'", "lnk: unknown key"),
        ("link = 'ftp://x'", "link: link 'ftp://x': unknown scheme"),
        ("link = 'emu://?boards=3'", "emulated module has 3x4 axes"),
        ("link = 5", "link: must be a string"),
        ("[module]\nboards = 5", "module.boards: 5 boards x 4 axes = 20"),
        ("[module]\nboards = 'six'", "module.boards: must be an integer"),
        ("[module]\nbords = 6", "module.bords: unknown key"),
        ("[limits]\njoint_rad = 0.6", "limits.joint_rad: 0.6 outside (0, 0.436]"),
        ("[limits]\nvelocity_rad_s = -1.0", "limits.velocity_rad_s: -1 outside (0, 50]"),
        ("[limits]\nvelocity_rad_s = nan", "limits.velocity_rad_s: must be finite"),
        ("[limits]\nacceleration_rad_s2 = inf", "must be finite"),
        ("[limits]\ntension_max_n = true", "limits.tension_max_n: must be a number"),
        ("[limits]\nstream_hz = 200.0", "limits.stream_hz: 200 outside (0, 100]"),
        ("[control]\nrate_hz = 5", "control.rate_hz: 5 outside [10, 2000]"),
        ("[control]\nsilent_board_cycles = 60", "not below the boards' 50 ms watchdog"),
        ("[api]\nmode = 0o666", "api.mode: 0o666: must give the owner rw and others nothing"),
        ("[api]\nmode = 'rw'", "api.mode: 'rw' is not an octal mode"),
        ("[api]\nmode = 0o400", "api.mode"),
        ("[api.tcp]\nhost = '0.0.0.0'\ntoken = '0123456789abcdefXX'", "not a loopback address"),
        ("[api.tcp]\nhost = 'localhost'\ntoken = '0123456789abcdefXX'", "not an IP address"),
        ("[api.tcp]\nport = 7000", "needs a token of >= 16 characters"),
        ("[api.tcp]\ntoken = 'short'", "needs a token"),
        ("[api.tcp]\ntoken_file = 'missing'", "api.tcp.token_file: cannot read"),
        ("[api.tcp]\ntoken = '0123456789abcdefXX'\nport = 70000", "api.tcp.port: 70000 outside"),
        ("[telemetry]\nenabled = 1", "telemetry.enabled: must be true or false"),
        ("[telemetry]\nchunk_cycles = 10", "telemetry.chunk_cycles: 10 outside"),
        ("table = '../x.fot'", "table: '../x.fot' must be a file name"),
        ("module = 3", "[module] must be a table"),
    ],
)
def test_refusals_are_one_line_naming_file_and_key(tmp_path: Path, text: str,
                                                   fragment: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(FileFormatError) as info:
        load_config(path)
    message = str(info.value)
    assert fragment in message
    assert message.startswith(str(path))
    assert "\n" not in message.strip() or "TOML" in message


def test_unreadable_and_binary(tmp_path: Path) -> None:
    with pytest.raises(FileFormatError, match="cannot read config"):
        load_config(tmp_path / "nope.toml")
    p = tmp_path / "bin.toml"
    p.write_bytes(b"\xff\xfe\x00")
    with pytest.raises(FileFormatError, match="not UTF-8"):
        load_config(p)


def test_with_link_checks_the_url() -> None:
    cfg = DaemonConfig()
    assert cfg.with_link("emu://?seed=4").link == "emu://?seed=4"
    with pytest.raises(FileFormatError, match="unknown scheme"):
        cfg.with_link("bogus://")


def test_default_socket_path_env(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.setenv("FO_SOCKET", str(tmp_path / "s.sock"))
    assert default_socket_path() == tmp_path / "s.sock"
    monkeypatch.delenv("FO_SOCKET")
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    assert default_socket_path() == tmp_path / "fo" / "daemon.sock"
    monkeypatch.delenv("XDG_RUNTIME_DIR")
    assert str(default_socket_path()).startswith("/tmp/fo-")


def test_realtime_section(tmp_path: Path) -> None:
    from fo_firmware_host.realtime import RealtimeRequest

    # opt-in, but for the GC guard and the user tuning (no privilege needed)
    tuned = RealtimeRequest.unprivileged(best_effort=True)
    assert load_config(write(tmp_path, "")).realtime.request() == tuned
    assert load_config(EXAMPLE).realtime.request() == tuned
    assert load_config(write(tmp_path, "[realtime]\ngc = false\nuser_tuning = false\n")
                       ).realtime.request().empty
    cfg = load_config(write(tmp_path, """
[realtime]
policy = "rr"
priority = 30
cpus = [1, 0, 1]
lock_memory = true
gc = true
cpu_latency_us = 0
"""))
    assert cfg.realtime.request() == RealtimeRequest(policy="rr", priority=30, cpus=(0, 1),
                                                     lock_memory=True, freeze_gc=True,
                                                     helpers_elsewhere=True, cpu_latency_us=0)


@pytest.mark.parametrize(("argv", "policy", "cpus", "tuned"), [
    ([], "fifo", (1,), False),  # no flag: the config's [realtime] (the demo's daemon)
    (["--realtime", "--cpus", "0"], "fifo", (0,), False),
    (["--cpus", "0"], None, (0,), True),
    (["--no-user-tuning"], None, None, False),
    (["--cpu-latency-us", "0"], "fifo", (1,), False),  # alone: added to the config's
    (["--rt-priority", "30", "--no-rt-kernel-workers"], "fifo", (1,), False),  # the same
])
def test_fo_daemon_flags_replace_the_realtime_section_only_when_given(
        tmp_path: Path, argv: list[str], policy: str | None, cpus: tuple[int, ...] | None,
        tuned: bool) -> None:
    """`fo daemon --config` runs the config's SCHED_FIFO set-up unless a real-time flag
    replaces it (the user tuning, the flags' default, used to replace it: `fo demo`'s daemon
    ran under normal scheduling); the GC guard stays either way."""
    import argparse

    from fo_firmware_host.daemon.service import Daemon
    from tools import daemon as fo_daemon

    cfg = load_config(write(tmp_path, '[realtime]\npolicy = "fifo"\ncpus = [1]\n'
                                      "lock_memory = true\nkernel_workers = true\n"
                                      "cpu_latency_us = 5\n"))
    parser = argparse.ArgumentParser()
    fo_daemon.register(parser.add_subparsers())
    args = parser.parse_args(["daemon", *argv])
    request = Daemon(cfg, realtime=fo_daemon.realtime_request(args, cfg)).realtime
    assert (request.policy, request.cpus) == (policy, cpus)
    assert request.lock_memory == (policy is not None)
    assert (request.fair_slice_s is not None) == tuned
    assert request.freeze_gc
    assert request.cpu_latency_us == (0 if "--cpu-latency-us" in argv else 5)  # kept as gc
    assert request.priority == (30 if "--rt-priority" in argv else 20)
    kept = argv in ([], ["--cpu-latency-us", "0"])  # the section's kernel_workers
    assert (request.kernel_workers is not None) == (kept or "--realtime" in argv)


@pytest.mark.parametrize(("text", "words"), [
    ('policy = "idle"', "realtime.policy: 'idle'"),
    ("priority = 0", "realtime.priority: 0 outside [1, 99]"),
    ("cpus = [-1]", "realtime.cpus: must be a list"),
    ('cpus = "1"', "realtime.cpus: must be a list"),
    ("gc = 1", "realtime.gc: must be true or false"),
    ("cpu_latency_us = -1", "realtime.cpu_latency_us: -1 outside"),
    ("cpu_latency_us = 0.5", "realtime.cpu_latency_us: must be an integer"),
    ("nice = 5", "realtime.nice: unknown key"),
])
def test_realtime_refusals(tmp_path: Path, text: str, words: str) -> None:
    with pytest.raises(FileFormatError, match=r"daemon\.toml") as info:
        load_config(write(tmp_path, f"[realtime]\n{text}\n"))
    assert words in str(info.value)


def test_degraded_policy_is_stop_unless_allowed(tmp_path: Path) -> None:
    path = tmp_path / "d.toml"
    path.write_text('version = 1\n[control]\ndegraded = "allow"\n')
    assert load_config(path).control.degraded == "allow"
    path.write_text("version = 1\n")
    assert load_config(path).control.degraded == "stop"
    path.write_text('version = 1\n[control]\ndegraded = "sometimes"\n')
    with pytest.raises(FileFormatError, match=r"control\.degraded: must be one of stop, allow"):
        load_config(path)


@pytest.mark.parametrize(("link", "rate", "silent"), [
    ("emu://", 1000.0, 20),
    ("emu://?link=classic", CLASSIC_SYNC_HZ, 15),
    ("emu://?link=fd", 1000.0, 20),
    ("can://slcan/dev/ttyACM0?bitrate=1000000", CLASSIC_SYNC_HZ, 15),
    ("can://socketcan/can0?bitrate=1000000&fd=1&data_bitrate=5000000", 1000.0, 20),
])
def test_rate_and_silence_follow_the_link_kind(tmp_path: Path, link: str, rate: float,
                                               silent: int) -> None:
    """No [control] rate: classic CAN's 333.3 Hz (the bus holds no more for 24 axes), and a
    silence that stays below the boards' 50 ms watchdog at it; `--link` derives both again,
    a rate the file gave stays."""
    cfg = load_config(write(tmp_path, f'link = "{link}"\n'))
    assert (cfg.control.rate_hz, cfg.control.silent_board_cycles) == (rate, silent)
    assert cfg.control.silent_board_cycles / cfg.control.rate_hz < 0.05
    moved = load_config(write(tmp_path, "")).with_link(link).control
    assert (moved.rate_hz, moved.silent_board_cycles) == (rate, silent)
    given = load_config(write(tmp_path, "[control]\nrate_hz = 250\n")).with_link(link).control
    assert (given.rate_hz, given.silent_board_cycles) == (250.0, 11)
