"""Tests for the systemd integration: unit files, networkd file, sd_notify client.

* The unit is checked with ``systemd-analyze verify``. verify insists that
  ``ExecStart=`` names an existing executable (the venv at /opt/gripd/venv
  exists only on the rig), so the test verifies a copy in which only that path
  is replaced by a stub script. verify does not resolve ``User=``/``Group=``
  (it stays silent without a ``gripd`` user), so a separate test runs
  ``systemd-sysusers --root`` on a throwaway tree and checks that it creates
  every user and group the unit names.
* ``80-can0.network`` is parsed by the real ``systemd-networkd`` in private
  mount and network namespaces (needs root; nothing on the host is touched)
  and its keys are checked against an allow-list with configparser.
* The notifier is tested against real ``AF_UNIX`` datagram sockets, for
  filesystem and abstract addresses, with no sleeps.
"""

from __future__ import annotations

import configparser
import errno
import importlib.util
import math
import os
import re
import selectors
import shutil
import socket
import stat
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType

import pytest

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from gripd.notify import SdNotifier, ticks_between_pings  # noqa: E402

SYSTEMD_DIR = REPO / "systemd"
UNIT = SYSTEMD_DIR / "gripd.service"
NETWORK = SYSTEMD_DIR / "80-can0.network"
SYSUSERS = SYSTEMD_DIR / "gripd.sysusers.conf"
TMPFILES = SYSTEMD_DIR / "gripd.tmpfiles.conf"
README = SYSTEMD_DIR / "README.md"
INSTALLED_EXE = "/opt/gripd/venv/bin/gripd"


# --------------------------------------------------------------------------- helpers
def parse_unit(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment, in order (keys may repeat)."""
    out: list[tuple[str, str, str]] = []
    section = ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("[") and line.endswith("]"):
            section = line[1:-1]
            continue
        key, sep, value = line.partition("=")
        assert sep, f"not an assignment: {raw!r}"
        assert not value.endswith("\\"), "line continuations are not expected"
        out.append((section, key.strip(), value.strip()))
    return out


def unit_values(section: str, key: str) -> list[str]:
    return [v for s, k, v in parse_unit(UNIT.read_text()) if s == section and k == key]


def unit_value(section: str, key: str) -> str:
    values = unit_values(section, key)
    assert len(values) == 1, f"[{section}] {key}= set {len(values)} times"
    return values[0]


def seconds(span: str) -> float:
    """Parse the systemd time spans used here: '1s', '100ms', '2', '60s'."""
    m = re.fullmatch(r"(\d+(?:\.\d+)?)\s*(ms|s|min)?", span)
    assert m, span
    factor = {"ms": 1e-3, "s": 1.0, None: 1.0, "min": 60.0}[m.group(2)]
    return float(m.group(1)) * factor


def systemd_env() -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("SYSTEMD_")}
    env["SYSTEMD_COLORS"] = "0"
    env["SYSTEMD_PAGER"] = "cat"
    return env


def need(tool: str) -> str:
    path = shutil.which(tool)
    if path is None:
        pytest.skip(f"{tool} not installed")
    return path


def man_args() -> list[str]:
    """Check Documentation=man: pages only where man pages are installed."""
    man = shutil.which("man")
    if man is not None:
        probe = subprocess.run(
            [man, "-w", "5", "systemd.exec"], capture_output=True, check=False, timeout=30
        )
        if probe.returncode == 0:
            return []
    return ["--man=no"]


def verify(unit: Path) -> subprocess.CompletedProcess[str]:
    analyze = need("systemd-analyze")
    return subprocess.run(
        [analyze, "verify", *man_args(), "--generators=no", str(unit)],
        capture_output=True,
        text=True,
        env=systemd_env(),
        check=False,
        timeout=60,
    )


def unit_with_stub_execstart(tmp_path: Path) -> tuple[Path, Path]:
    """Copy of the unit whose ExecStart= runs a stub; asserts nothing else changed."""
    stub = tmp_path / "gripd-stub"
    stub.write_text("#!/bin/sh\nexit 0\n")
    stub.chmod(0o755)
    original = UNIT.read_text()
    lines = original.splitlines(keepends=True)
    idx = [i for i, line in enumerate(lines) if line.startswith("ExecStart=")]
    assert len(idx) == 1, "exactly one ExecStart= line expected"
    assert lines[idx[0]].startswith(f"ExecStart={INSTALLED_EXE} ")
    lines[idx[0]] = lines[idx[0]].replace(INSTALLED_EXE, str(stub), 1)
    rewritten = "".join(lines)

    old, new = original.splitlines(), rewritten.splitlines()
    assert len(old) == len(new)
    changed = [(a, b) for a, b in zip(old, new, strict=True) if a != b]
    assert changed == [
        (
            f"ExecStart={INSTALLED_EXE} run --config /etc/gripd/gripd.yaml",
            f"ExecStart={stub} run --config /etc/gripd/gripd.yaml",
        )
    ]
    unit_dir = tmp_path / "units"
    unit_dir.mkdir()
    copy = unit_dir / "gripd.service"  # verify derives the unit name from it
    copy.write_text(rewritten)
    return copy, stub


def minimal_root(tmp_path: Path) -> Path:
    """A throwaway filesystem root with just enough for sysusers/tmpfiles."""
    root = tmp_path / "root"
    (root / "etc").mkdir(parents=True)
    (root / "etc/passwd").write_text("root:x:0:0:root:/root:/bin/sh\n")
    (root / "etc/group").write_text("root:x:0:\ndialout:x:20:\n")
    (root / "etc/shadow").write_text("root:*:19000:0:99999:7:::\n")
    (root / "etc/gshadow").write_text("root:*::\ndialout:*::\n")
    return root


def run_sysusers(root: Path) -> None:
    tool = need("systemd-sysusers")
    subprocess.run(
        [tool, f"--root={root}", str(SYSUSERS)],
        check=True,
        capture_output=True,
        env=systemd_env(),
        timeout=60,
    )


def read_db(path: Path) -> dict[str, list[str]]:
    return {line.split(":")[0]: line.split(":") for line in path.read_text().splitlines() if line}


# --------------------------------------------------------------------------- unit file
def test_unit_verify_prints_nothing(tmp_path: Path) -> None:
    unit, _ = unit_with_stub_execstart(tmp_path)
    result = verify(unit)
    assert (result.stdout + result.stderr) == ""
    assert result.returncode == 0


def test_unit_verify_catches_errors(tmp_path: Path) -> None:
    """The check above has teeth: a typo in a key is reported."""
    unit, _ = unit_with_stub_execstart(tmp_path)
    unit.write_text(unit.read_text().replace("WatchdogSec=", "WatchdogSecs=", 1))
    result = verify(unit)
    assert "WatchdogSecs" in result.stdout + result.stderr


def test_unit_verify_only_misses_the_rig_venv() -> None:
    """Unmodified, verify's only complaint may be the absent /opt/gripd venv."""
    result = verify(UNIT)
    output = (result.stdout + result.stderr).strip()
    if os.access(INSTALLED_EXE, os.X_OK):
        assert output == ""
        assert result.returncode == 0
    else:
        lines = output.splitlines()
        assert lines, "verify should report the missing ExecStart binary"
        for line in lines:
            assert INSTALLED_EXE in line and "is not executable" in line, line


def test_unit_key_decisions() -> None:
    assert unit_value("Service", "Type") == "notify"
    assert unit_value("Service", "NotifyAccess") == "main"
    assert unit_value("Service", "ExecStart") == (
        f"{INSTALLED_EXE} run --config /etc/gripd/gripd.yaml"
    )
    assert unit_value("Service", "Restart") == "on-failure"
    assert seconds(unit_value("Service", "RestartSec")) >= 1
    assert int(unit_value("Unit", "StartLimitBurst")) >= 3
    assert seconds(unit_value("Service", "TimeoutStopSec")) <= 5
    assert unit_value("Service", "KillMode") == "mixed"
    assert unit_value("Service", "User") == "gripd"
    assert unit_value("Service", "Group") == "gripd"
    assert "DynamicUser" not in {k for _, k, _ in parse_unit(UNIT.read_text())}
    # Real time without capabilities.
    assert unit_value("Service", "RestrictRealtime") == "no"
    assert int(unit_value("Service", "LimitRTPRIO")) >= 80
    assert unit_value("Service", "LimitMEMLOCK") == "infinity"
    assert unit_value("Service", "LimitNICE") == "20"  # the I/O process back to nice 0
    assert unit_value("Service", "CapabilityBoundingSet") == ""
    assert unit_value("Service", "NoNewPrivileges") == "yes"
    assert unit_value("Service", "ProtectSystem") == "strict"
    families = set(unit_value("Service", "RestrictAddressFamilies").split())
    assert families == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_CAN", "AF_NETLINK"}
    assert unit_value("Service", "StateDirectory").split()[0] == "gripd"
    assert unit_value("Service", "ConfigurationDirectory") == "gripd"


def test_unit_does_not_restart_a_refused_config_but_restarts_a_missing_bus() -> None:
    from gripd.errors import ConfigError, GripdError

    prevented = {int(v) for v in unit_value("Service", "RestartPreventExitStatus").split()}
    assert prevented == {ConfigError.exit_code}
    assert GripdError.exit_code not in prevented  # driver failed to open: retry


def test_unit_watchdog_matches_the_loop_ping_period() -> None:
    """WatchdogSec= leaves room for >= 5 missed 100 ms pings; the helper agrees."""
    timeout_s = seconds(unit_value("Service", "WatchdogSec"))
    assert timeout_s >= 5 * 0.1
    env = {"NOTIFY_SOCKET": "/nonexistent/notify", "WATCHDOG_USEC": str(int(timeout_s * 1e6))}
    with SdNotifier(env) as sd:
        assert sd.watchdog_timeout_s == pytest.approx(timeout_s)
        assert ticks_between_pings(sd, period_s=0.002) == 50  # every 100 ms at 2 ms/tick


def test_unit_does_not_restrict_device_access() -> None:
    """Serial ports must stay reachable: nothing may install a device allow-list.

    PrivateDevices= hides them, and any DeviceAllow= (also the one implied by
    ProtectClock=yes) makes DevicePolicy=auto an allow-list.
    """
    keys = {k: v for s, k, v in parse_unit(UNIT.read_text()) if s == "Service"}
    assert keys.get("PrivateDevices", "no") == "no"
    assert keys.get("ProtectClock", "no") == "no"
    assert "DeviceAllow" not in keys
    assert keys.get("DevicePolicy", "auto") == "auto"
    assert "dialout" in unit_value("Service", "SupplementaryGroups").split()


def test_unit_dependencies_exist() -> None:
    dirs = [Path(d) for d in ("/lib/systemd/system", "/usr/lib/systemd/system")]
    dirs = [d for d in dirs if d.is_dir()]
    if not dirs:
        pytest.skip("no systemd unit directory on this machine")
    names = {
        name
        for key in ("Wants", "After", "WantedBy")
        for section in ("Unit", "Install")
        for value in unit_values(section, key)
        for name in value.split()
    }
    assert names
    for name in names:
        assert any((d / name).exists() for d in dirs), f"{name} is not a known unit"


# --------------------------------------------------------------------------- sysusers, tmpfiles
def test_sysusers_creates_everything_the_unit_runs_as(tmp_path: Path) -> None:
    root = minimal_root(tmp_path)
    run_sysusers(root)
    passwd, group = read_db(root / "etc/passwd"), read_db(root / "etc/group")
    user = unit_value("Service", "User")
    assert user in passwd
    assert passwd[user][5] == "/var/lib/gripd"
    assert passwd[user][6].endswith("nologin")
    assert int(passwd[user][2]) < 1000, "must be a system user"
    for name in [
        unit_value("Service", "Group"),
        *unit_value("Service", "SupplementaryGroups").split(),
    ]:
        assert name in group, name
    assert user in group["dialout"][3].split(",")


def test_tmpfiles_creates_state_dirs(tmp_path: Path) -> None:
    root = minimal_root(tmp_path)
    run_sysusers(root)
    tool = need("systemd-tmpfiles")
    subprocess.run(
        [tool, f"--root={root}", "--create", str(TMPFILES)],
        check=True,
        capture_output=True,
        env=systemd_env(),
        timeout=60,
    )
    uid = int(read_db(root / "etc/passwd")["gripd"][2])
    mode = int(unit_value("Service", "StateDirectoryMode"), 8)
    for rel in ("var/lib/gripd", "var/lib/gripd/recordings"):
        st = (root / rel).stat()
        assert stat.S_ISDIR(st.st_mode)
        assert stat.S_IMODE(st.st_mode) == mode, rel
        if os.geteuid() == 0:
            assert st.st_uid == uid, rel
    assert (root / "etc/gripd").is_dir()
    state_dirs = unit_value("Service", "StateDirectory").split()
    assert state_dirs == ["gripd", "gripd/recordings"]


# --------------------------------------------------------------------------- networkd file
# Allow-list of the keys 80-can0.network may use (all documented in
# systemd.network(5) of systemd 252, Debian 12).
NETWORK_ALLOWED = {
    "Match": {"Name"},
    "Link": {"RequiredForOnline"},
    "CAN": {
        "BitRate",
        "SamplePoint",
        "RestartSec",
        "BusErrorReporting",
        "Termination",
        "ListenOnly",
        "TripleSampling",
    },
}


def test_network_file_keys() -> None:
    cp = configparser.ConfigParser(interpolation=None, strict=True)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read_string(NETWORK.read_text())
    assert set(cp.sections()) <= set(NETWORK_ALLOWED)
    for section in cp.sections():
        assert set(cp[section]) <= NETWORK_ALLOWED[section], section
    assert cp["Match"]["Name"] == "can0"
    assert cp["CAN"]["BitRate"] == "1M"
    assert cp["CAN"]["RestartSec"] == "100ms"
    assert cp["CAN"]["BusErrorReporting"] == "yes"
    assert cp["Link"]["RequiredForOnline"] == "no"


def _find_networkd() -> str | None:
    for cand in ("/lib/systemd/systemd-networkd", "/usr/lib/systemd/systemd-networkd"):
        if os.access(cand, os.X_OK):
            return cand
    return None


def test_network_file_parsed_by_networkd(tmp_path: Path) -> None:
    """The real networkd parser, in throwaway mount + network namespaces.

    A canary file with a bogus key proves the directory was parsed and that
    warnings are visible; 80-can0.network must produce none.
    """
    networkd = _find_networkd()
    unshare = shutil.which("unshare")
    if networkd is None or unshare is None:
        pytest.skip("systemd-networkd or unshare not installed")
    if os.geteuid() != 0:
        pytest.skip("needs root for private mount/network namespaces")
    if not Path("/etc/systemd").is_dir():
        pytest.skip("no /etc/systemd to mount over")
    conf = tmp_path / "network"
    conf.mkdir()
    shutil.copy(NETWORK, conf / NETWORK.name)
    (conf / "99-gripd-canary.network").write_text(
        "[Match]\nName=gripdcanary0\n[CAN]\nGripdCanaryKey=1\n"
    )
    # /run (no D-Bus, no state of the host's networkd) and /etc/systemd are
    # private tmpfs mounts; the shell then becomes networkd (exec).
    script = (
        "set -e; mount -t tmpfs tmpfs /run; mount -t tmpfs tmpfs /etc/systemd; "
        "mkdir -p /run/systemd/netif /etc/systemd/network; "
        "chown systemd-network:systemd-network /run/systemd/netif 2>/dev/null || true; "
        'cp "$1"/*.network /etc/systemd/network/; exec "$2"'
    )
    env = systemd_env()
    env.update(SYSTEMD_LOG_LEVEL="debug", SYSTEMD_LOG_TARGET="console", SYSTEMD_LOG_COLOR="0")
    proc = subprocess.Popen(
        [
            unshare,
            "--mount",
            "--net",
            "--propagation",
            "private",
            "sh",
            "-c",
            script,
            "sh",
            str(conf),
            networkd,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        bufsize=0,
        env=env,
    )
    assert proc.stdout is not None
    fd = proc.stdout.fileno()
    data = b""
    deadline = time.monotonic() + 20
    try:
        # Raw reads on the fd: select() would not see data already sitting in
        # a Python-level buffer.
        with selectors.DefaultSelector() as sel:
            sel.register(fd, selectors.EVENT_READ)
            while b"Enumeration completed" not in data and time.monotonic() < deadline:
                if not sel.select(timeout=deadline - time.monotonic()):
                    break
                chunk = os.read(fd, 65536)
                if not chunk:
                    break  # networkd exited
                data += chunk
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    output = data.decode(errors="replace")
    lines = output.splitlines()
    assert "Enumeration completed" in output, output
    assert re.search(r"99-gripd-canary\.network:\d+: Unknown key", output), output
    ours = [line for line in lines if NETWORK.name in line]
    assert ours == [], "\n".join(ours)


def test_readme_documents_the_equivalent_ip_commands() -> None:
    text = README.read_text()
    assert "ip link set can0 type can bitrate 1000000 restart-ms 100 berr-reporting on" in text
    assert "ip link set can0 up" in text
    for needle in (
        "systemctl daemon-reload",
        "enable --now gripd",
        "systemd-sysusers",
        "systemd-tmpfiles",
        "/opt/gripd/venv",
        "systemctl status gripd",
    ):
        assert needle in text, needle


# --------------------------------------------------------------------------- notifier
def recv_all(sock: socket.socket) -> list[bytes]:
    """Every datagram queued on a non-blocking socket, without waiting."""
    out: list[bytes] = []
    while True:
        try:
            out.append(sock.recv(4096))
        except BlockingIOError:
            return out


@pytest.fixture(params=["path", "abstract"])
def receiver(request: pytest.FixtureRequest) -> Iterator[tuple[socket.socket, str]]:
    """A bound AF_UNIX datagram socket standing in for systemd, and its NOTIFY_SOCKET."""
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.setblocking(False)
    with tempfile.TemporaryDirectory(prefix="sdn-") as tmp:  # short: sun_path <= 107 bytes
        if request.param == "path":
            path = os.path.join(tmp, "notify")
            sock.bind(path)
            address = path
        else:
            name = f"gripd-test-{os.getpid()}-{uuid.uuid4().hex}"
            sock.bind("\0" + name)
            address = "@" + name
        try:
            yield sock, address
        finally:
            sock.close()


def test_ready_and_status_arrive(receiver: tuple[socket.socket, str]) -> None:
    sock, address = receiver
    with SdNotifier({"NOTIFY_SOCKET": address}) as sd:
        assert sd.enabled and sd.address == address
        assert sd.ready("connected: arm, gripper")
        assert sd.status("loop 500 Hz\nsecond line")
        assert sd.ready()
        assert recv_all(sock) == [
            b"READY=1\nSTATUS=connected: arm, gripper",
            b"STATUS=loop 500 Hz second line",  # a newline cannot inject assignments
            b"READY=1",
        ]
        assert sd.send_errors == 0


def test_watchdog_stopping_raw_and_extend(receiver: tuple[socket.socket, str]) -> None:
    sock, address = receiver
    with SdNotifier({"NOTIFY_SOCKET": address, "WATCHDOG_USEC": "1000000"}) as sd:
        assert sd.watchdog()
        assert sd.watchdog()
        assert sd.extend_timeout(2.5)
        assert sd.notify("WATCHDOG=trigger")
        assert sd.stopping("SIGTERM")
        assert sd.stopping()
    assert recv_all(sock) == [
        b"WATCHDOG=1",
        b"WATCHDOG=1",
        b"EXTEND_TIMEOUT_USEC=2500000",
        b"WATCHDOG=trigger",
        b"STOPPING=1\nSTATUS=SIGTERM",
        b"STOPPING=1",
    ]


def test_watchdog_from_another_thread_carries_the_process_pid(
    receiver: tuple[socket.socket, str],
) -> None:
    """NotifyAccess=main accepts pings from the control thread: the kernel sends the tgid."""
    sock, address = receiver
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_PASSCRED, 1)
    sd = SdNotifier({"NOTIFY_SOCKET": address})
    tids: list[int] = []

    def ping() -> None:
        tids.append(threading.get_native_id())
        assert sd.watchdog()

    t = threading.Thread(target=ping)
    t.start()
    t.join()
    sd.close()
    with selectors.DefaultSelector() as sel:
        sel.register(sock, selectors.EVENT_READ)
        assert sel.select(timeout=5), "datagram did not arrive"
    ucred = struct.Struct("iII")
    msg, ancdata, _, _ = sock.recvmsg(64, socket.CMSG_SPACE(ucred.size))
    assert msg == b"WATCHDOG=1"
    creds = [
        d for lvl, typ, d in ancdata if lvl == socket.SOL_SOCKET and typ == socket.SCM_CREDENTIALS
    ]
    assert creds
    pid, _, _ = ucred.unpack(creds[0][: ucred.size])
    assert pid == os.getpid()
    assert tids and tids[0] != os.getpid()


def test_without_notify_socket_everything_is_a_noop() -> None:
    sd = SdNotifier({"WATCHDOG_USEC": "1000000"})
    assert not sd.enabled
    assert sd.address is None
    assert sd.watchdog_interval_s is None  # nobody to ping
    assert sd.watchdog_usec is None
    assert not sd.ready("x")
    assert not sd.status("x")
    assert not sd.watchdog()
    assert not sd.stopping()
    assert not sd.notify("READY=1")
    assert not sd.extend_timeout(1)
    assert sd.send_errors == 0
    assert ticks_between_pings(sd, 0.002) is None
    sd.close()
    sd.close()


@pytest.mark.parametrize("value", ["", "relative/path", "@", "vsock:2:1234"])
def test_unusable_notify_socket_disables(value: str) -> None:
    sd = SdNotifier({"NOTIFY_SOCKET": value})
    assert not sd.enabled
    assert not sd.watchdog()
    assert sd.send_errors == 0


def test_absent_socket_path_counts_errors_without_raising(tmp_path: Path) -> None:
    sd = SdNotifier({"NOTIFY_SOCKET": str(tmp_path / "no-such-socket")})
    assert sd.enabled
    assert not sd.watchdog()
    assert not sd.ready("x")
    assert sd.send_errors == 2
    assert sd.last_errno == errno.ENOENT
    sd.close()


def test_receiver_gone_counts_errors(tmp_path: Path) -> None:
    """A socket file whose owner closed it (systemd restarted) -> ECONNREFUSED."""
    path = str(tmp_path / "dead")
    dead = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    dead.bind(path)
    dead.close()
    with SdNotifier({"NOTIFY_SOCKET": path}) as sd:
        assert not sd.watchdog()
        assert sd.send_errors == 1
        assert sd.last_errno == errno.ECONNREFUSED


def test_full_receiver_never_blocks(receiver: tuple[socket.socket, str]) -> None:
    """A blocking send to a full receiver would wait until it reads: the test would hang
    (pytest-timeout) instead of seeing EAGAIN, so no stopwatch is needed."""
    sock, address = receiver
    sd = SdNotifier({"NOTIFY_SOCKET": address})
    sent = 0
    for _ in range(100_000):
        if not sd.watchdog():
            break
        sent += 1
    else:
        pytest.fail("the receiver never filled up")
    for _ in range(99):
        assert not sd.watchdog()
    assert not sd.status("still full")
    assert sd.send_errors == 101
    assert sd.last_errno in (errno.EAGAIN, errno.EWOULDBLOCK)
    assert sent > 0
    received = recv_all(sock)
    assert len(received) == sent
    assert set(received) == {b"WATCHDOG=1"}
    assert sd.watchdog(), "sending works again once systemd reads"
    assert recv_all(sock) == [b"WATCHDOG=1"]
    sd.close()


@pytest.mark.parametrize(
    ("usec", "pid", "interval_s"),
    [
        ("1000000", None, 0.5),
        ("1000000", "OWN", 0.5),
        (" 250000\n", None, 0.125),
        ("1000000", "OTHER", None),
        ("1000000", "garbage", None),
        ("1000000", "0", None),
        ("0", None, None),
        ("-5", None, None),
        ("soon", None, None),
        ("", None, None),
        (None, "OWN", None),
    ],
)
def test_watchdog_environment(usec: str | None, pid: str | None, interval_s: float | None) -> None:
    own = 4242
    env = {"NOTIFY_SOCKET": "@gripd-test-unused"}
    if usec is not None:
        env["WATCHDOG_USEC"] = usec
    if pid is not None:
        env["WATCHDOG_PID"] = {"OWN": str(own), "OTHER": str(own + 1)}.get(pid, pid)
    with SdNotifier(env, pid=own) as sd:
        if interval_s is None:
            assert sd.watchdog_interval_s is None
            assert sd.watchdog_timeout_s is None
        else:
            assert sd.watchdog_interval_s == pytest.approx(interval_s)
            assert sd.watchdog_timeout_s == pytest.approx(2 * interval_s)


def test_watchdog_pid_defaults_to_this_process() -> None:
    env = {"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": "2000000", "WATCHDOG_PID": str(os.getpid())}
    with SdNotifier(env) as sd:
        assert sd.watchdog_interval_s == pytest.approx(1.0)
    env["WATCHDOG_PID"] = str(os.getppid())
    with SdNotifier(env) as sd:
        assert sd.watchdog_interval_s is None


def test_from_os_environ_and_unset(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NOTIFY_SOCKET", "@gripd-test-env")
    monkeypatch.setenv("WATCHDOG_USEC", "1000000")
    monkeypatch.delenv("WATCHDOG_PID", raising=False)
    with SdNotifier(unset_environment=True) as sd:
        assert sd.address == "@gripd-test-env"
        assert sd.watchdog_interval_s == pytest.approx(0.5)
    assert "NOTIFY_SOCKET" not in os.environ
    assert "WATCHDOG_USEC" not in os.environ


def test_close_is_idempotent_and_context_manager_closes(
    receiver: tuple[socket.socket, str],
) -> None:
    sock, address = receiver
    with SdNotifier({"NOTIFY_SOCKET": address}) as sd:
        inside = sd.enabled
    after = sd.enabled
    assert inside and not after
    sd.close()
    sd.close()
    assert not sd.watchdog()
    assert sd.send_errors == 0  # closed is "disabled", not an error
    assert recv_all(sock) == []


def test_ticks_between_pings() -> None:
    def make(usec: int) -> SdNotifier:
        return SdNotifier({"NOTIFY_SOCKET": "@x", "WATCHDOG_USEC": str(usec)})

    assert ticks_between_pings(make(1_000_000), 0.002) == 50  # capped at 100 ms
    assert ticks_between_pings(make(100_000), 0.002) == 25  # half of 100 ms
    assert ticks_between_pings(make(3_000), 0.002) == 1  # never less than every tick
    with pytest.raises(ValueError):
        ticks_between_pings(make(1_000_000), 0)


# --------------------------------------------------------------------------- cyclictest parser
def _load_bench() -> ModuleType:
    path = REPO / "tests" / "bench" / "cyclictest.py"
    spec = importlib.util.spec_from_file_location("gripd_bench_cyclictest", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


HISTFILE = """\
# Histogram
000000 000000
000010 000050
000020 000040
000100 000009
001999 000000
002000 000001
# Total: 000000100
# Min Latencies: 00010
# Avg Latencies: 00042
# Max Latencies: 25000
# Histogram Overflows: 00001
# Histogram Overflow at cycle number:
# Thread 0: 00042
"""


def test_cyclictest_histogram_parsing_and_figures() -> None:
    bench = _load_bench()
    hist = bench.parse_histfile(HISTFILE)
    assert hist.buckets == {10: 50, 20: 40, 100: 9, 2000: 1}
    assert hist.overflows == 1 and hist.samples == 101
    assert (hist.min_us, hist.avg_us, hist.max_us) == (10, 42.0, 25000)
    res = bench.summarise(
        hist, interval_us=2000, policy="SCHED_FIFO", priority=80, duration_s=0.202
    )
    assert res["samples"] == 101
    assert res["p50_us"] == 20.0  # rank 51 of 101: past the fifty 10 us samples
    assert res["p99_us"] == 2000.0  # rank 100: the 2000 us bucket
    assert res["p999_us"] == float("inf")  # rank 101: an overflow
    assert res["late_samples"] == 2  # the 2000 us sample + the overflow
    assert res["max_us"] == 25000


def test_percentiles_from_histogram() -> None:
    bench = _load_bench()
    pct = bench.percentiles_from_histogram({1: 1, 2: 1, 3: 1, 4: 1}, (25, 50, 75, 100))
    assert pct == {25: 1.0, 50: 2.0, 75: 3.0, 100: 4.0}
    many = {v: 1 for v in range(1, 1001)}
    assert bench.percentiles_from_histogram(many, (99.9,)) == {99.9: 999.0}
    assert bench.percentiles_from_histogram({5: 3}, (50,), overflows=10, overflow_value=-1.0) == {
        50: -1.0
    }
    assert math.isnan(bench.percentiles_from_histogram({}, (50,))[50])
    with pytest.raises(ValueError):
        bench.percentiles_from_histogram({1: 1}, (0,))
