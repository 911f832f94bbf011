"""Workers die with their parent (build/lifeline.py): after a SIGKILL of a multi-worker ingest, no
process it started (workers, the Manager, the forkserver, the resource tracker) is left after 10 s. And
a Ray address where nothing listens fails within its timeout, in one line; a SIGTERM meanwhile stops
the command at once."""

from __future__ import annotations

import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from karnet_data.build.ray_runner import wait_for_address
from karnet_data.errors import ConfigError

KARNET = [sys.executable, "-m", "karnet_cli"]


def session(sid: int) -> list[tuple[int, str]]:
    """The live (not zombie) processes of session `sid`, with their command lines."""
    found = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
            command = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":
            found.append((int(entry.name), command[:120]))
    return found


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_no_process_of_a_sigkilled_multi_worker_ingest_outlives_it_by_10_s(tmp_path: Path) -> None:
    out = tmp_path / "hw"
    build = subprocess.Popen(
        [
            *KARNET,
            "ingest",
            "highway",
            "--out",
            str(out),
            "--episodes",
            "4",
            "--steps",
            "300",
            "--workers",
            "2",
        ],
        start_new_session=True,  # its session holds every process it starts
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while not (len(session(build.pid)) >= 5 and list(tmp_path.glob(".hw.tmp-*/data/*"))):
            assert time.monotonic() < deadline and build.poll() is None, "the workers never started"
            time.sleep(0.2)  # the build, its forkserver, Manager, tracker and workers, writing shards
        started = session(build.pid)
    finally:
        build.kill()
        build.wait()
    killed = time.monotonic()
    while (left := session(build.pid)) and time.monotonic() - killed < 10:
        time.sleep(0.1)
    assert left == [], f"still running 10 s after the SIGKILL: {left} (of {started})"
    assert not out.exists()


def test_a_ray_address_where_nothing_listens_fails_within_its_timeout() -> None:
    with socket.socket() as probe:  # a port that was free a moment ago and that nothing listens on
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(
        ConfigError, match=rf"cannot reach the Ray cluster at 127\.0\.0\.1:{port} .* within 0\.6 s"
    ):
        wait_for_address(f"127.0.0.1:{port}", 0.6)
    assert time.monotonic() - start < 2.0
    with pytest.raises(ConfigError, match=r"ray://127\.0\.0\.1"):
        wait_for_address(f"ray://127.0.0.1:{port}", 0.3)


def test_a_listening_address_is_reached_at_once_and_auto_is_left_to_ray() -> None:
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        start = time.monotonic()
        wait_for_address(f"127.0.0.1:{server.getsockname()[1]}", 5.0)
        assert time.monotonic() - start < 1.0
    wait_for_address("auto", 0.1)  # no host:port: Ray finds the cluster itself


def test_ingest_with_an_unreachable_ray_address_is_one_line_and_a_sigterm_stops_it_at_once(
    tmp_path: Path,
) -> None:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    args = [*KARNET, "ingest", "highway", "--out", str(tmp_path / "hw"), "--episodes", "1", "--steps", "31",
            "--ray-address", f"127.0.0.1:{port}"]  # fmt: skip
    quick = subprocess.run([*args, "--ray-timeout-s", "1"], capture_output=True, text=True, timeout=120)
    assert quick.returncode == 1 and "Traceback" not in quick.stderr
    assert (
        quick.stderr.strip()
        .splitlines()[-1]
        .startswith(f"error: cannot reach the Ray cluster at 127.0.0.1:{port}")
    )
    waiting = subprocess.Popen([*args, "--ray-timeout-s", "300"], stderr=subprocess.PIPE, text=True)
    time.sleep(6)  # imports, the destination, then the wait for the address
    sent = time.monotonic()
    waiting.send_signal(signal.SIGTERM)
    _, err = waiting.communicate(timeout=60)
    assert waiting.returncode == 143 and time.monotonic() - sent < 5.0, err
    assert err.strip().splitlines()[-1] == "karnet: stopped by SIGTERM; unfinished output was removed"
    assert sorted(p.name for p in tmp_path.iterdir()) == []
