"""Real autopilot firmware in software-in-the-loop (SITL): ArduCopter and PX4 (SIH) started as
processes, and the ground station's side of them over pymavlink (``haptic sim --vehicle
ardupilot-sitl|px4-sitl`` and the tests that fly the real firmware; ``docs/sitl.md``).

- :func:`find_autopilots` finds the firmware (tarballs are unpacked once into a cache).
- :class:`ArduCopterSitl` and :class:`Px4Sitl` run one instance each in a temporary work
  folder, on an instance number whose ports are free, and stop it (TERM, then KILL).
- :class:`GroundStation` waits for the autopilot, sets and confirms parameters, uploads an
  inclusion fence, switches modes, arms and takes off, each wait bounded by a deadline.
- :func:`prepare_flight` does all of it: the vehicle hovers at an altitude, ready for the
  onboard node (ArduCopter in GUIDED, PX4 in AUTO.LOITER), at :attr:`Flight.node_url`.
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import dataclasses
import errno
import fcntl
import hashlib
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tarfile
import tempfile
import time
from collections import deque
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

from firmware_iface import mavlink_link as ml

AUTOPILOTS_ENV = "HAPTIC_AUTOPILOTS"
TIMEOUT_SCALE_ENV = "HAPTIC_SITL_TIMEOUT_SCALE"
HOME = (47.397742, 8.545594, 488.0)
"""lat deg, lon deg, alt m AMSL: ArduCopter's ``--home``; PX4 SIH's home is the same place (its
ground is at 489.4 m)."""
EARTH_RADIUS_M = 6378137.0
INSTANCES = range(10)
"""PX4 gives instances above 9 one shared offboard port (14549): only 0-9 are used."""
MAV_TYPE_GCS = 6
MAV_SYS_STATUS_PREARM_CHECK = 1 << 28
EKF_POS_HORIZ_ABS = 1 << 4
EKF_CONST_POS_MODE = 1 << 7
GPS_FIX_3D = 3
MAV_MISSION_TYPE_FENCE = 1
MAV_MISSION_ACCEPTED = 0
MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION = 5001
MAV_FRAME_GLOBAL = 0
MAV_PARAM_TYPE_REAL32 = 9
FORCE_DISARM = 21196.0
ARDUPILOT_STREAMS_HZ = {
    "SYS_STATUS": 2.0, "GPS_RAW_INT": 2.0, "EKF_STATUS_REPORT": 2.0,
    "GLOBAL_POSITION_INT": 10.0, "LOCAL_POSITION_NED": 10.0, "EXTENDED_SYS_STATE": 2.0,
}
"""What the ground station asks ArduCopter for on SERIAL0 (it streams nothing unasked)."""
TRUTH_MESSAGES = {"ardupilot": "SIM_STATE", "px4": "HIL_STATE_QUATERNION"}
"""The simulator's true state: ArduCopter's SIM_STATE (alt in m), PX4 SIH's
HIL_STATE_QUATERNION (alt in mm); both lat/lon in degE7."""
ARDUPILOT_BENCH_PARAMS: dict[str, float] = {
    "FS_THR_ENABLE": 0,  # no RC receiver: otherwise prearm fails "RC not found" for ever
}
"""ArduCopter on a no-RC ground-station bench (docs/sitl.md): ``FS_GCS_ENABLE`` stays 0 (the
stock value), and SITL's own RC input stays on (sticks centred, throttle low), because its
"no pulses" (``SIM_RC_FAIL = 1``) reads as full stick deflection: GUIDED and LAND spin."""
PX4_BENCH_PARAMS: dict[str, float] = {
    "COM_OBL_RC_ACT": 5,  # offboard lost: hold (the stock Position mode descends without RC)
    "COM_RC_IN_MODE": 4,  # no RC and no joystick: stick input disabled
    "NAV_DLL_ACT": 0,  # ground-station link lost: no action
    "SDLOG_MODE": -1,  # no ulog (about 8 MB a flight)
    "EKF2_ACC_NOISE": 1.5,  # SIH's IMU noise in flight
    "EKF2_GYR_NOISE": 0.1,
    "MPC_XY_VEL_I_ACC": 2,
}
"""PX4 on a no-RC bench, with the SIH tuning that makes velocity legs track (docs/sitl.md)."""


class SitlNotFound(Exception):  # noqa: N818 (the name the CLI and tests use)
    """No SITL firmware of the asked kind where we looked; the message says how to get it."""


class SitlError(RuntimeError):
    """The firmware did not do what was asked in time (or exited); a one-line reason."""


def timeout_scale() -> float:
    """The factor for every SITL timeout: ``HAPTIC_SITL_TIMEOUT_SCALE`` (default 1), for
    slow or loaded machines."""
    value = os.environ.get(TIMEOUT_SCALE_ENV, "")
    try:
        return max(float(value), 0.1) if value else 1.0
    except ValueError:
        return 1.0


# ---------------------------------------------------------------------------------------------
# Finding the firmware


@dataclasses.dataclass(frozen=True)
class _Firmware:
    """Where one kind of firmware lives in a location, and how to get it."""

    label: str
    tarball: str
    folder: str
    binary: str
    build: str


FIRMWARE = {
    "ardupilot": _Firmware(
        "ArduCopter SITL", "arducopter-sitl.tar.gz", "arducopter-sitl", "arducopter",
        "build it in ArduPilot: ./waf configure --board sitl && ./waf copter",
    ),
    "px4": _Firmware(
        "PX4 SITL", "px4-sitl.tar.gz", "px4-sitl", "bin/px4",
        "build it in PX4-Autopilot v1.16: make px4_sitl_default",
    ),
}


def default_install() -> Path:
    """The default install location of the firmware tarballs or folders."""
    return Path.home() / ".local" / "share" / "haptic" / "autopilots"


def shared_autopilots() -> Path:
    """``<repo>/../shared/autopilots``: where the tests and CI find the firmware."""
    return Path(__file__).resolve().parents[1].parent / "shared" / "autopilots"


def cache_root() -> Path:
    """Where tarballs are unpacked: ``$XDG_CACHE_HOME/haptic/sitl`` (``~/.cache``)."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "haptic" / "sitl"


def find_autopilots(path: str | None = None, kind: str = "ardupilot") -> Path:
    """The unpacked firmware folder of ``kind`` (``"ardupilot"``: holds ``arducopter``;
    ``"px4"``: holds ``bin/px4`` and ``etc``).

    Looks in ``path`` if given, else in ``$HAPTIC_AUTOPILOTS`` if set (an explicit choice that
    does not hold the firmware is an error, never replaced by another), else in
    :func:`default_install` and :func:`shared_autopilots`. A location is the unpacked folder,
    a folder holding it or its tarball, or the tarball; tarballs are unpacked into
    :func:`cache_root`. Raises :class:`SitlNotFound` (one line) when none holds it.
    """
    firmware = FIRMWARE[_checked_kind(kind)]
    explicit = path or os.environ.get(AUTOPILOTS_ENV)
    places = [Path(explicit).expanduser()] if explicit else [default_install(),
                                                             shared_autopilots()]
    for place in places:
        found = _firmware_in(place, firmware)
        if found is not None:
            return found
    where = ", ".join(str(p) for p in places)
    raise SitlNotFound(
        f"no {firmware.label} found (looked in {where}): set {AUTOPILOTS_ENV} or --sitl to a "
        f"folder holding {firmware.tarball} or {firmware.folder}/{firmware.binary}, or "
        f"{firmware.build}"
    )


def _checked_kind(kind: str) -> str:
    """``kind`` if it is one we run ("ardupilot", "px4"); ValueError otherwise."""
    if kind not in FIRMWARE:
        raise ValueError(f"unknown SITL kind {kind!r} (ardupilot or px4)")
    return kind


def _firmware_in(place: Path, firmware: _Firmware) -> Path | None:
    """The unpacked firmware folder at ``place`` (unpacking a tarball), or None."""
    if place.is_file() and place.name.endswith(".tar.gz"):
        return _unpacked(place, firmware)
    for folder in (place, place / firmware.folder):
        if (folder / firmware.binary).is_file():
            return folder
    tarball = place / firmware.tarball
    return _unpacked(tarball, firmware) if tarball.is_file() else None


def _unpacked(tarball: Path, firmware: _Firmware) -> Path | None:
    """``tarball`` unpacked once into the cache, keyed by its SHA-256; safe against two
    processes unpacking at once (each unpacks into a temporary folder, the first rename wins)."""
    digest = hashlib.sha256(tarball.read_bytes()).hexdigest()[:16]
    final = cache_root() / f"{firmware.folder}-{digest}"
    if not (final / firmware.folder / firmware.binary).is_file():
        final.parent.mkdir(parents=True, exist_ok=True)
        staging = Path(tempfile.mkdtemp(prefix=f".{final.name}-", dir=final.parent))
        try:
            with tarfile.open(tarball) as archive:
                if hasattr(tarfile, "tar_filter"):  # Python >= 3.11.4: refuse paths outside
                    archive.extractall(staging, filter="tar")
                else:
                    archive.extractall(staging)  # older Pythons: trust our own tarballs
            with contextlib.suppress(OSError):  # another process won the race: use its copy
                staging.rename(final)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
    unpacked = final / firmware.folder
    return unpacked if (unpacked / firmware.binary).is_file() else None


# ---------------------------------------------------------------------------------------------
# Processes


def _port_free(port: int, kind: int) -> bool:
    """True when nothing on this machine has TCP/UDP ``port`` bound (on any address)."""
    with socket.socket(socket.AF_INET, kind) as probe:
        try:
            probe.bind(("0.0.0.0", port))
        except OSError:
            return False
    return True


_LIBC = ctypes.CDLL(None) if sys.platform.startswith("linux") else None
PR_SET_PDEATHSIG = 1


def _die_with_parent() -> None:
    """In the child before exec (Linux): SIGTERM when the thread that started it ends, so a
    test run killed hard leaves no firmware behind (libc is loaded before the fork)."""
    if _LIBC is not None:
        _LIBC.prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


_RUNNING: set[SitlProcess] = set()


@atexit.register
def _stop_all() -> None:
    """Stop every instance still running when the interpreter exits."""
    for process in list(_RUNNING):
        process.stop()


class SitlProcess:
    """One SITL firmware process in a temporary work folder of its own, on a free instance.

    Starts in the constructor and stops on :meth:`stop` (or leaving its ``with`` block, or at
    exit); a failed start stops what it started. Its output goes to ``firmware.log`` in the
    work folder, which is removed on stop unless ``keep_workdir``. On Linux the firmware also
    gets SIGTERM when the thread that started it ends (so that a killed test run leaves
    nothing behind): start it from a thread that outlives it, e.g. the main thread.
    """

    kind: ClassVar[str] = ""
    started_marker: ClassVar[str] = ""
    """A line the firmware prints once it listens for MAVLink."""
    busy_markers: ClassVar[tuple[str, ...]] = ()
    """Lines it prints when another process took its instance first (then we try another)."""
    stop_signal: ClassVar[signal.Signals] = signal.SIGTERM

    def __init__(self, firmware: str | Path | None = None,
                 params: Mapping[str, float] | None = None, instance: int | None = None,
                 keep_workdir: bool = False, start_timeout_s: float = 20.0) -> None:
        self.firmware = Path(firmware) if firmware else find_autopilots(None, self.kind)
        self.params = dict(params or {})
        self.keep_workdir = keep_workdir
        self.workdir = Path(tempfile.mkdtemp(prefix=f"haptic-{self.kind}-sitl-"))
        self.log_path = self.workdir / "firmware.log"
        self._log_offset = 0
        self.process: subprocess.Popen[bytes] | None = None
        self.instance = -1
        self.started_s = math.nan
        self.stop_s = math.nan
        """How long the last :meth:`stop` took, s."""
        try:
            self._start(instance, start_timeout_s * timeout_scale())
        except BaseException:
            self.stop()
            raise

    @property
    def node_url(self) -> str:
        """The pymavlink URL of the onboard node's (companion's) link."""
        raise NotImplementedError

    @property
    def gcs_url(self) -> str:
        """The pymavlink URL of the ground station's link."""
        raise NotImplementedError

    def command(self) -> list[str]:
        """The firmware's command line for :attr:`instance`."""
        raise NotImplementedError

    def environment(self) -> dict[str, str]:
        """The firmware's environment."""
        return dict(os.environ)

    def instance_free(self, instance: int) -> bool:
        """True when ``instance`` can be used now (its ports and lock are free)."""
        raise NotImplementedError

    def prepare(self) -> None:
        """Write what the firmware reads from its work folder before it starts."""

    def _start(self, instance: int | None, timeout_s: float) -> None:
        """Start on ``instance`` (or the first free one, trying the next if another process
        took it first) and wait until it listens."""
        self.prepare()
        if instance is not None and not self.instance_free(instance):
            raise SitlError(f"{self.kind} SITL: instance {instance} is taken (its ports or "
                            "lock are in use)")
        tried: list[int] = []
        for _ in range(3):
            self.instance = instance if instance is not None else self._free_instance(tried)
            tried.append(self.instance)
            self._launch()
            if self._wait_started(timeout_s):
                return
            if instance is not None:
                raise SitlError(f"{self.kind} SITL: instance {instance} is taken: "
                                f"{self.last_log_line()!r}")
        raise SitlError(f"{self.kind} SITL: instances {tried} were taken while starting")

    def _free_instance(self, tried: Sequence[int]) -> int:
        """The first free instance not yet tried."""
        for n in INSTANCES:
            if n not in tried and self.instance_free(n):
                return n
        raise SitlError(f"{self.kind} SITL: no free instance in {INSTANCES.start}.."
                        f"{INSTANCES.stop - 1} (their ports or locks are in use)")

    def _launch(self) -> None:
        """Start the process, its output appended to the log."""
        with open(self.log_path, "ab") as log:
            self._log_offset = log.tell()
            self.process = subprocess.Popen(
                self.command(), cwd=self.workdir, env=self.environment(),
                stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                start_new_session=True, preexec_fn=_die_with_parent,
            )
        self.started_s = time.monotonic()
        _RUNNING.add(self)

    def _wait_started(self, timeout_s: float) -> bool:
        """True once the log shows :attr:`started_marker`; False when the process exited
        because its instance was taken (it is then reaped); SitlError otherwise."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            text = self._log_since_launch()
            if self.started_marker in text:
                return True
            if self.process is not None and self.process.poll() is not None:
                text = self._log_since_launch()  # all it printed: it may have said why last
                if any(marker in text for marker in self.busy_markers):
                    self._reap()
                    return False
                self.check_alive()
            time.sleep(0.05)  # no message to wait on before it listens
        raise SitlError(f"{self.kind} SITL instance {self.instance} did not start within "
                        f"{timeout_s:.0f} s: {self.last_log_line()!r}")

    def _log_since_launch(self) -> str:
        """What the firmware printed since the last launch."""
        with open(self.log_path, "rb") as log:
            log.seek(self._log_offset)
            return log.read().decode(errors="replace")

    def last_log_line(self) -> str:
        """The firmware's last non-empty output line (for error messages)."""
        with contextlib.suppress(OSError):
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
            return lines[-1].strip() if lines else ""
        return ""

    def alive(self) -> bool:
        """True while the process runs."""
        return self.process is not None and self.process.poll() is None

    def check_alive(self) -> None:
        """Raise SitlError (with its last output line) if the process has exited."""
        if self.process is not None and self.process.poll() is not None:
            raise SitlError(f"{self.kind} SITL instance {self.instance} exited with code "
                            f"{self.process.returncode}: {self.last_log_line()!r}")

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop the process (:attr:`stop_signal`, then SIGKILL after ``timeout_s``) and
        remove the work folder unless kept; True if it had to be killed."""
        killed = self._reap(timeout_s)
        _RUNNING.discard(self)
        if not self.keep_workdir:
            shutil.rmtree(self.workdir, ignore_errors=True)
        return killed

    def _reap(self, timeout_s: float = 10.0) -> bool:
        """Signal, wait, kill if needed; True if killed."""
        process, self.process = self.process, None
        if process is None:
            return False
        t0 = time.monotonic()
        killed = False
        if process.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(self.stop_signal)
            try:
                process.wait(timeout_s)
            except subprocess.TimeoutExpired:
                killed = True
                process.kill()
                process.wait()
        self.stop_s = time.monotonic() - t0
        return killed

    def __enter__(self) -> SitlProcess:
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def __repr__(self) -> str:
        return f"{type(self).__name__}(instance={self.instance}, workdir={str(self.workdir)!r})"


def arducopter_port(instance: int, serial: int) -> int:
    """The TCP port of ArduCopter SITL instance ``instance``'s SERIAL ``serial`` (0, 1, 2):
    5760, 5762 and 5763, plus 10 per instance."""
    return 5760 + (0, 2, 3)[serial] + 10 * instance


class ArduCopterSitl(SitlProcess):
    """ArduCopter SITL (``--model +``, home :data:`HOME`, parameters wiped): SERIAL0 (TCP
    5760+10N) is the ground station's, SERIAL1 (5762+10N) the node's. ``params`` are set at
    boot (a defaults file after ``copter.parm``); the simulation runs at ``speedup`` (also
    ``SIM_SPEEDUP`` at run time) and starts only once a client connects to SERIAL0."""

    kind = "ardupilot"
    started_marker = "Waiting for connection"
    busy_markers = ("Address already in use", "bind failed")

    def __init__(self, firmware: str | Path | None = None,
                 params: Mapping[str, float] | None = None, speedup: float = 10.0,
                 instance: int | None = None, keep_workdir: bool = False,
                 start_timeout_s: float = 20.0) -> None:
        self.speedup = speedup
        super().__init__(firmware, params, instance, keep_workdir, start_timeout_s)

    def port(self, serial: int) -> int:
        """The TCP port of SERIAL ``serial`` (0, 1 or 2)."""
        return arducopter_port(self.instance, serial)

    @property
    def node_url(self) -> str:
        return f"tcp:127.0.0.1:{self.port(1)}"

    @property
    def gcs_url(self) -> str:
        return f"tcp:127.0.0.1:{self.port(0)}"

    def prepare(self) -> None:
        lines = [f"{name} {_param_text(value)}" for name, value in self.params.items()]
        (self.workdir / "haptic.parm").write_text("\n".join(lines) + "\n")

    def command(self) -> list[str]:
        defaults = f"{self.firmware / 'copter.parm'},{self.workdir / 'haptic.parm'}"
        home = ",".join(str(v) for v in (*HOME, 0))
        return [str(self.firmware / "arducopter"), "--model", "+", "--speedup",
                str(self.speedup), "--defaults", defaults, "-I", str(self.instance),
                "--home", home, "--sim-address", "127.0.0.1", "-w"]

    def instance_free(self, instance: int) -> bool:
        return all(_port_free(arducopter_port(instance, serial), socket.SOCK_STREAM)
                   for serial in (0, 1, 2))


class Px4Sitl(SitlProcess):
    """PX4 SITL with its SIH simulator (``sihsim_quadx``, real time), no ulog. ``params`` are
    set at boot (``PX4_PARAM_<NAME>``). The node's link is the offboard one (PX4 sends to UDP
    14540+N); the ground station's is UDP 18570+N (PX4 answers whoever sends there). Its
    MAVLink system id is N+1."""

    kind = "px4"
    started_marker = "Startup script returned successfully"
    busy_markers = ("already running",)
    lock_folder: ClassVar[Path] = Path("/tmp")
    """PX4 keeps ``px4_lock-N`` here (hard-coded, whatever TMPDIR says), locked with a POSIX
    record lock (``fcntl``/``lockf``, not ``flock``) while it runs."""

    @property
    def node_url(self) -> str:
        return f"udpin:127.0.0.1:{14540 + self.instance if self.instance <= 9 else 14549}"

    @property
    def gcs_url(self) -> str:
        return f"udpout:127.0.0.1:{18570 + self.instance}"

    @property
    def system_id(self) -> int:
        """PX4 SITL's MAVLink system id: instance + 1."""
        return self.instance + 1

    def command(self) -> list[str]:
        return [str(self.firmware / "bin" / "px4"), "-d", "-i", str(self.instance), "-w",
                str(self.workdir), str(self.firmware / "etc")]

    def environment(self) -> dict[str, str]:
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        params = {"SDLOG_MODE": -1, **self.params}
        env.update({f"PX4_PARAM_{name}": _param_text(value) for name, value in params.items()})
        return env

    def instance_free(self, instance: int) -> bool:
        ports = (14540 + instance, 14580 + instance, 18570 + instance)
        return not self._lock_held(instance) and all(
            _port_free(port, socket.SOCK_DGRAM) for port in ports)

    def _lock_held(self, instance: int) -> bool:
        """True when a running PX4 holds instance ``instance``'s lock file."""
        path = self.lock_folder / f"px4_lock-{instance}"
        try:
            fd = os.open(path, os.O_RDWR)  # an exclusive POSIX lock needs write access
        except OSError:
            return False
        try:
            fcntl.lockf(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as error:
            return error.errno in (errno.EAGAIN, errno.EACCES)
        finally:
            os.close(fd)  # closing releases our lock
        return False


def _param_text(value: float) -> str:
    """A parameter value as firmware reads it: integers without a decimal point."""
    return str(int(value)) if float(value).is_integer() else repr(float(value))


SITL_CLASSES: dict[str, type[SitlProcess]] = {"ardupilot": ArduCopterSitl, "px4": Px4Sitl}


def start_sitl(kind: str, firmware: str | Path | None = None,
               params: Mapping[str, float] | None = None, **options: Any) -> SitlProcess:
    """Start SITL firmware of ``kind`` (``"ardupilot"`` or ``"px4"``); ``firmware`` is its
    unpacked folder (default: :func:`find_autopilots`); ``options`` go to its class."""
    return SITL_CLASSES[_checked_kind(kind)](firmware, params, **options)


# ---------------------------------------------------------------------------------------------
# The ground station


def _mode_numbers(kind: str, name: str) -> tuple[int, int]:
    """``MAV_CMD_DO_SET_MODE``'s param2 and param3 for mode ``name`` of ``kind``."""
    name = name.upper()
    if kind == "ardupilot":
        for number, mode in ml.ARDUCOPTER_MODES.items():
            if mode == name:
                return number, 0
    else:
        main_name, _, sub_name = name.partition(".")
        mains = {mode: number for number, mode in ml.PX4_MAIN_MODES.items()}
        subs = {mode: number for number, mode in ml.PX4_AUTO_SUB_MODES.items()}
        if main_name in mains and (not sub_name or (main_name == "AUTO" and sub_name in subs)):
            return mains[main_name], subs.get(sub_name, 0)
    raise ValueError(f"unknown {kind} mode {name!r}")


def ned_offset_to_global(north_m: float, east_m: float,
                         origin: tuple[float, float] = HOME[:2]) -> tuple[float, float]:
    """lat, lon (deg) ``north_m``, ``east_m`` from ``origin`` (flat earth: fences of a few
    hundred metres)."""
    lat0, lon0 = origin
    lat = lat0 + math.degrees(north_m / EARTH_RADIUS_M)
    lon = lon0 + math.degrees(east_m / (EARTH_RADIUS_M * math.cos(math.radians(lat0))))
    return lat, lon


def square_fence(half_side_m: float) -> list[tuple[float, float]]:
    """An inclusion fence: the square of ``2 * half_side_m`` around home, as (north_m,
    east_m) vertices."""
    h = half_side_m
    return [(h, h), (h, -h), (-h, -h), (-h, h)]


class GroundStation:
    """The ground station's pymavlink link to a SITL autopilot (system 255, component 190).

    Every wait reads messages until a deadline (scaled by :func:`timeout_scale`) and raises
    SitlError naming what was awaited and the last STATUSTEXT. While it reads it sends its
    HEARTBEAT at 1 Hz and keeps the latest message of each type (:attr:`latest`) and the
    recent STATUSTEXTs (:attr:`statustexts`). ``alive`` (e.g. the process's ``check_alive``)
    is called while waiting, so a firmware that exits fails the wait at once.
    """

    HEARTBEAT_PERIOD_S = 1.0
    RESEND_S = 1.0
    SECOND_ACK_S = 0.1

    def __init__(self, url: str, kind: str, alive: Callable[[], None] | None = None,
                 source_system: int = 255, source_component: int = 190) -> None:
        self.kind = kind
        self.alive = alive
        self.scale = timeout_scale()
        self.conn: Any = ml.connect(url, source_system, source_component)
        self.mavlink = ml.mavutil().mavlink
        self.target_system = 0
        self.target_component = ml.MAV_COMP_ID_AUTOPILOT1
        self.latest: dict[str, Any] = {}
        self.statustexts: deque[str] = deque(maxlen=50)
        self.truth_origin: tuple[float, float, float] | None = None
        """lat, lon (deg), alt (m): the first truth sample, origin of :meth:`truth_ned_m`."""
        self._heartbeat_due_s = -math.inf
        self._chunk_id = 0
        self._chunks = ""

    def close(self) -> None:
        """Close the link."""
        self.conn.close()

    def __enter__(self) -> GroundStation:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def last_statustext(self) -> str:
        """The last STATUSTEXT received ("" if none)."""
        return self.statustexts[-1] if self.statustexts else ""

    def _reason(self, what: str, timeout_s: float) -> str:
        """One line: what did not happen in time, with the last STATUSTEXT."""
        return (f"{self.kind}: {what} within {timeout_s:.0f} s (last STATUSTEXT: "
                f"{self.last_statustext!r})")

    def _send_heartbeat(self) -> None:
        """Our HEARTBEAT, when due (ArduPilot forwards STATUSTEXT only to links it heard)."""
        now = time.monotonic()
        if now >= self._heartbeat_due_s:
            self._heartbeat_due_s = now + self.HEARTBEAT_PERIOD_S
            self.conn.mav.heartbeat_send(MAV_TYPE_GCS, ml.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def _take(self, msg: Any) -> bool:
        """Note ``msg``; True if it is the autopilot's (learning its system id from its first
        HEARTBEAT)."""
        kind = msg.get_type()
        if kind == "BAD_DATA":
            return False
        if not self.target_system:
            if kind != "HEARTBEAT" or msg.autopilot not in ml.FLAVOURS:
                return False
            self.target_system = msg.get_srcSystem()
        if (msg.get_srcSystem(), msg.get_srcComponent()) != (self.target_system,
                                                             self.target_component):
            return False  # e.g. the node's messages, which the autopilot forwards
        if kind == "STATUSTEXT":
            self._take_statustext(msg)
        self.latest[kind] = msg
        return True

    def _take_statustext(self, msg: Any) -> None:
        """Keep a STATUSTEXT, joining the chunks of a long one (PX4 splits at 50 characters
        and ends its texts with a tab)."""
        chunk_id = getattr(msg, "id", 0)
        if chunk_id and chunk_id == self._chunk_id and self.statustexts:
            self._chunks += msg.text
            self.statustexts[-1] = self._chunks.strip()
        else:
            self._chunks = msg.text
            self.statustexts.append(msg.text.strip())
        self._chunk_id = chunk_id

    def recv(self, timeout_s: float) -> Any | None:
        """The autopilot's next message, or None after ``timeout_s`` (unscaled)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._send_heartbeat()
            if self.alive is not None:
                self.alive()
            left = deadline - time.monotonic()
            msg = self.conn.recv_match(blocking=True, timeout=max(0.0, min(left, 0.2)))
            if msg is not None and self._take(msg):
                return msg
            if time.monotonic() >= deadline:
                return None

    def wait_message(self, types: str | Iterable[str], timeout_s: float, what: str = "",
                     condition: Callable[[Any], bool] | None = None) -> Any:
        """The next message of ``types`` for which ``condition`` holds, within ``timeout_s``
        (scaled); SitlError naming ``what`` otherwise."""
        wanted = {types} if isinstance(types, str) else set(types)
        limit_s = timeout_s * self.scale
        deadline = time.monotonic() + limit_s
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is not None and msg.get_type() in wanted and (condition is None
                                                                   or condition(msg)):
                return msg
        raise SitlError(self._reason(what or f"no {'/'.join(sorted(wanted))}", limit_s))

    def catch_up(self, limit: int = 100_000) -> int:
        """Take every message that has arrived, without waiting (after a pause in reading,
        so that :attr:`latest` is current and the next message is fresh); how many."""
        taken = 0
        for msg in ml.drain(self.conn, limit):
            taken += self._take(msg)
        self._send_heartbeat()
        return taken

    def watch(self, duration_s: float) -> list[Any]:
        """Every autopilot message for ``duration_s`` (unscaled), keeping the link alive."""
        deadline = time.monotonic() + duration_s
        seen = []
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is not None:
                seen.append(msg)
        return seen

    def wait_heartbeat(self, timeout_s: float = 30.0) -> Any:
        """The autopilot's HEARTBEAT (and so its system id)."""
        return self.wait_message("HEARTBEAT", timeout_s, "no autopilot HEARTBEAT")

    # -- commands and parameters

    def _our_ack(self, msg: Any, command: int) -> bool:
        """True for a COMMAND_ACK to our ``command`` (both autopilots fill the ack's target
        with the sender; they send acks to other senders' commands on every link)."""
        return (msg.get_type() == "COMMAND_ACK" and msg.command == command
                and getattr(msg, "target_system", 0) in (0, self.conn.mav.srcSystem)
                and getattr(msg, "target_component", 0) in (0, self.conn.mav.srcComponent))

    def command(self, command: int, *params: float, timeout_s: float = 10.0) -> int:
        """Send COMMAND_LONG ``command`` (up to 7 params; resent each second) and return its
        COMMAND_ACK's result (``MAV_RESULT``). PX4 may answer twice within milliseconds
        (DO_SET_MODE: ACCEPTED, then TEMPORARILY_REJECTED): the last ack within
        :attr:`SECOND_ACK_S` of the first is the answer."""
        values = [*params, *[0.0] * (7 - len(params))]
        limit_s = timeout_s * self.scale
        deadline = time.monotonic() + limit_s
        for confirmation in range(256):
            self.conn.mav.command_long_send(self.target_system, self.target_component,
                                            command, confirmation, *values)
            resend_s = min(deadline, time.monotonic() + self.RESEND_S)
            while (left := resend_s - time.monotonic()) > 0:
                msg = self.recv(left)
                if msg is not None and self._our_ack(msg, command):
                    return self._last_result(command, int(msg.result))
            if time.monotonic() >= deadline:
                break
        raise SitlError(self._reason(f"no COMMAND_ACK to command {command}", limit_s))

    def _last_result(self, command: int, result: int) -> int:
        """``result``, or that of a second ack to ``command`` arriving right after it."""
        if self.kind != "px4":
            return result
        deadline = time.monotonic() + self.SECOND_ACK_S
        while (left := deadline - time.monotonic()) > 0:
            msg = self.recv(left)
            if msg is not None and self._our_ack(msg, command):
                result = int(msg.result)
        return result

    def command_accepted(self, command: int, *params: float, what: str,
                         timeout_s: float = 10.0) -> None:
        """:meth:`command`, raising SitlError unless it is accepted."""
        result = self.command(command, *params, timeout_s=timeout_s)
        if result != ml.MAV_RESULT_ACCEPTED:
            raise SitlError(f"{self.kind}: {what} refused (MAV_RESULT {result}; last "
                            f"STATUSTEXT: {self.last_statustext!r})")

    def set_message_interval(self, message_id: int, rate_hz: float,
                             timeout_s: float = 10.0) -> int:
        """Ask for message ``message_id`` at ``rate_hz`` (0: off); the COMMAND_ACK result."""
        interval_us = 1e6 / rate_hz if rate_hz > 0 else -1.0
        return self.command(ml.MAV_CMD_SET_MESSAGE_INTERVAL, message_id, interval_us,
                            timeout_s=timeout_s)

    def request_streams(self, rates_hz: Mapping[str, float]) -> None:
        """Ask for each message (by name) at its rate; SitlError if one is refused."""
        for name, rate_hz in rates_hz.items():
            message_id = getattr(self.mavlink, f"MAVLINK_MSG_ID_{name}")
            result = self.set_message_interval(message_id, rate_hz)
            if result != ml.MAV_RESULT_ACCEPTED:
                raise SitlError(f"{self.kind}: SET_MESSAGE_INTERVAL {name} refused "
                                f"(MAV_RESULT {result})")

    def _bytewise(self) -> bool:
        """True when integer parameters travel as their bytes in the float (PX4)."""
        return self.kind == "px4"

    def _decode(self, msg: Any) -> float:
        """A PARAM_VALUE's value."""
        if self._bytewise() and msg.param_type != MAV_PARAM_TYPE_REAL32:
            return float(struct.unpack("<i", struct.pack("<f", msg.param_value))[0])
        return float(msg.param_value)

    def _encode(self, value: float, param_type: int) -> float:
        """The float that carries ``value`` of ``param_type``."""
        if self._bytewise() and param_type != MAV_PARAM_TYPE_REAL32:
            return float(struct.unpack("<f", struct.pack("<i", int(value)))[0])
        return float(value)

    def _param_value(self, name: str, send: Callable[[], None], timeout_s: float,
                     condition: Callable[[Any], bool] = lambda msg: True) -> Any:
        """The PARAM_VALUE of ``name`` that meets ``condition``, ``send`` sent and resent."""
        limit_s = timeout_s * self.scale
        deadline = time.monotonic() + limit_s
        while time.monotonic() < deadline:
            send()
            resend_s = min(deadline, time.monotonic() + self.RESEND_S)
            while (left := resend_s - time.monotonic()) > 0:
                msg = self.recv(left)
                if (msg is not None and msg.get_type() == "PARAM_VALUE"
                        and msg.param_id == name and condition(msg)):
                    return msg
        raise SitlError(self._reason(f"no PARAM_VALUE for {name} (unknown parameter?)",
                                     limit_s))

    def read_param(self, name: str, timeout_s: float = 10.0) -> float:
        """Parameter ``name``'s value."""
        return self._decode(self._read_param(name, timeout_s))

    def _read_param(self, name: str, timeout_s: float) -> Any:
        """Parameter ``name``'s PARAM_VALUE."""
        return self._param_value(name, lambda: self.conn.mav.param_request_read_send(
            self.target_system, self.target_component, name.encode(), -1), timeout_s)

    def set_param(self, name: str, value: float, timeout_s: float = 10.0) -> float:
        """Set parameter ``name`` and return the value its PARAM_VALUE confirms; SitlError
        if it is not confirmed."""
        param_type = self._read_param(name, timeout_s).param_type
        carried = self._encode(value, param_type)
        msg = self._param_value(
            name, lambda: self.conn.mav.param_set_send(
                self.target_system, self.target_component, name.encode(), carried, param_type),
            timeout_s, lambda msg: _close(self._decode(msg), value))
        return self._decode(msg)

    def set_params(self, params: Mapping[str, float]) -> None:
        """:meth:`set_param` each."""
        for name, value in params.items():
            self.set_param(name, value)

    def check_params(self, params: Mapping[str, float]) -> None:
        """SitlError unless each parameter has the given value (e.g. those set at boot)."""
        for name, value in params.items():
            actual = self.read_param(name)
            if not _close(actual, value):
                raise SitlError(f"{self.kind}: parameter {name} is {actual:g}, not {value:g}")

    # -- state

    def heartbeat(self) -> Any:
        """The autopilot's latest HEARTBEAT read (waiting for one if none yet); this and the
        state below are as of the messages read so far (see :meth:`catch_up`)."""
        return self.latest.get("HEARTBEAT") or self.wait_heartbeat()

    def mode(self) -> str:
        """The flight mode's name, from the latest HEARTBEAT."""
        return ml.mode_name(self.kind, self.heartbeat().custom_mode)

    def armed(self) -> bool:
        """True when the latest HEARTBEAT says armed."""
        return bool(self.heartbeat().base_mode & ml.MAV_MODE_FLAG_SAFETY_ARMED)

    def landed_state(self) -> str:
        """``EXTENDED_SYS_STATE.landed_state``'s name ("UNKNOWN" before one arrived)."""
        msg = self.latest.get("EXTENDED_SYS_STATE")
        return ml.LANDED_STATE_NAMES.get(msg.landed_state, "UNKNOWN") if msg else "UNKNOWN"

    def position_ned_m(self, timeout_s: float = 5.0) -> tuple[float, float, float]:
        """The autopilot's estimate of its position from the next LOCAL_POSITION_NED after
        catching up (north, east, down; m from the EKF origin, about home)."""
        self.catch_up()
        msg = self.wait_message("LOCAL_POSITION_NED", timeout_s)
        return float(msg.x), float(msg.y), float(msg.z)

    def request_truth(self, rate_hz: float = 10.0) -> tuple[float, float, float]:
        """Ask for the simulator's true state (:data:`TRUTH_MESSAGES`) at ``rate_hz``; the
        first sample becomes (and is returned as) :attr:`truth_origin` (ask on the ground)."""
        name = TRUTH_MESSAGES[self.kind]
        self.request_streams({name: rate_hz})
        self.truth_origin = _truth_lla(self.wait_message(name, 10.0))
        return self.truth_origin

    def truth_ned_m(self, timeout_s: float = 5.0) -> tuple[float, float, float]:
        """The vehicle's true position (north, east, down; m) from :attr:`truth_origin`
        (after :meth:`request_truth`), from the simulator rather than the autopilot's
        estimate."""
        if self.truth_origin is None:
            self.request_truth()
        self.catch_up()
        return self.truth_ned_of(self.wait_message(TRUTH_MESSAGES[self.kind], timeout_s))

    def truth_ned_of(self, msg: Any) -> tuple[float, float, float]:
        """The true position (north, east, down; m from :attr:`truth_origin`) in a truth
        message (:data:`TRUTH_MESSAGES`) already received."""
        assert self.truth_origin is not None
        lat0, lon0, alt0 = self.truth_origin
        lat, lon, alt = _truth_lla(msg)
        north = math.radians(lat - lat0) * EARTH_RADIUS_M
        east = math.radians(lon - lon0) * EARTH_RADIUS_M * math.cos(math.radians(lat0))
        return north, east, alt0 - alt

    def ready_to_arm(self) -> bool:
        """True when the latest messages say arming in a position mode will pass.

        ArduCopter: SYS_STATUS's prearm bit healthy, EKF_STATUS_REPORT using an absolute
        horizontal position (not constant-position mode) and a 3-D GPS fix. PX4: SYS_STATUS's
        prearm bit healthy and a global position (GLOBAL_POSITION_INT arriving).
        """
        status = self.latest.get("SYS_STATUS")
        if status is None or not status.onboard_control_sensors_health & \
                MAV_SYS_STATUS_PREARM_CHECK:
            return False
        if self.kind == "px4":
            return "GLOBAL_POSITION_INT" in self.latest
        ekf, gps = self.latest.get("EKF_STATUS_REPORT"), self.latest.get("GPS_RAW_INT")
        return (ekf is not None and gps is not None and gps.fix_type >= GPS_FIX_3D
                and bool(ekf.flags & EKF_POS_HORIZ_ABS) and not ekf.flags & EKF_CONST_POS_MODE)

    def wait_ready_to_arm(self, timeout_s: float = 90.0) -> None:
        """Wait until :meth:`ready_to_arm`."""
        self.wait_message(("SYS_STATUS", "EKF_STATUS_REPORT", "GPS_RAW_INT",
                           "GLOBAL_POSITION_INT"), timeout_s, "not ready to arm",
                          lambda msg: self.ready_to_arm())

    # -- flying

    def set_mode(self, name: str, timeout_s: float = 10.0) -> None:
        """Switch to mode ``name`` (ArduCopter: "GUIDED", "LAND", ...; PX4: "POSCTL",
        "AUTO.LOITER", "AUTO.LAND", ...) and wait until the HEARTBEAT shows it."""
        main, sub = _mode_numbers(self.kind, name)
        self.command_accepted(ml.MAV_CMD_DO_SET_MODE, ml.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                              main, sub, what=f"mode {name}", timeout_s=timeout_s)
        self.wait_message("HEARTBEAT", timeout_s, f"mode not {name}",
                          lambda msg: self.mode() == name.upper())

    def set_speedup(self, speedup: float) -> None:
        """ArduCopter SITL only: run the simulation ``speedup`` times faster than real time
        (``SIM_SPEEDUP``, taken at run time; stream rates are in simulated time)."""
        if self.kind != "ardupilot":
            raise ValueError("only ArduCopter SITL has a speedup (PX4 SIH runs in real time)")
        self.set_param("SIM_SPEEDUP", speedup)

    def arm(self, timeout_s: float = 10.0) -> None:
        """Arm and wait until the HEARTBEAT says armed."""
        self.command_accepted(ml.MAV_CMD_COMPONENT_ARM_DISARM, 1, what="arming",
                              timeout_s=timeout_s)
        self.wait_message("HEARTBEAT", timeout_s, "not armed", lambda msg: self.armed())

    def disarm(self, force: bool = False, timeout_s: float = 10.0) -> None:
        """Disarm (``force``: even in the air) and wait until the HEARTBEAT says disarmed."""
        self.command_accepted(ml.MAV_CMD_COMPONENT_ARM_DISARM, 0, FORCE_DISARM if force else 0,
                              what="disarming", timeout_s=timeout_s)
        self.wait_message("HEARTBEAT", timeout_s, "still armed", lambda msg: not self.armed())

    def takeoff(self, altitude_m: float, timeout_s: float = 10.0) -> None:
        """Send MAV_CMD_NAV_TAKEOFF to ``altitude_m`` above home (ArduCopter: in GUIDED and
        armed; PX4: armed, then it flies AUTO.TAKEOFF to ``MIS_TAKEOFF_ALT``, which this sets
        first, and AUTO.LOITER)."""
        if self.kind == "px4":
            self.set_param("MIS_TAKEOFF_ALT", altitude_m)
            altitude = math.nan  # PX4 reads param7 as AMSL; NaN: MIS_TAKEOFF_ALT
        else:
            altitude = altitude_m
        self.command_accepted(ml.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, math.nan, math.nan,
                              altitude, what="takeoff", timeout_s=timeout_s)

    def wait_hover(self, altitude_m: float, tolerance_m: float = 0.4,
                   speed_mps: float = 0.2, hold_s: float = 1.0, mode: str = "",
                   timeout_s: float = 40.0) -> None:
        """Wait until the vehicle has stayed within ``tolerance_m`` of ``altitude_m`` above
        home, climbing or sinking slower than ``speed_mps``, in the air (and in ``mode`` if
        given) for ``hold_s`` of the autopilot's messages."""
        since: list[float] = []

        def hovering(msg: Any) -> bool:
            steady = (abs(msg.relative_alt / 1000 - altitude_m) <= tolerance_m
                      and abs(msg.vz / 100) <= speed_mps and self.landed_state() == "IN_AIR"
                      and (not mode or self.mode() == mode))
            if not steady:
                since.clear()
                return False
            since.append(msg.time_boot_ms / 1000)
            return since[-1] - since[0] >= hold_s

        self.wait_message("GLOBAL_POSITION_INT", timeout_s,
                          f"not hovering at {altitude_m:g} m", hovering)

    def upload_fence(self, polygon_ne_m: Sequence[tuple[float, float]],
                     origin: tuple[float, float] = HOME[:2], timeout_s: float = 10.0) -> None:
        """Upload an inclusion fence polygon (vertices as (north_m, east_m) from ``origin``)
        with the mission protocol (mission type FENCE, MAV_CMD_NAV_FENCE_POLYGON_VERTEX_
        INCLUSION); SitlError unless the MISSION_ACK accepts it. ArduCopter's simulated
        proximity sensor (``PRX1_TYPE = 10``) sees this polygon."""
        vertices = [ned_offset_to_global(north, east, origin) for north, east in polygon_ne_m]
        limit_s = timeout_s * self.scale
        deadline = time.monotonic() + limit_s
        requested = False
        count_due_s = -math.inf
        while time.monotonic() < deadline:
            if not requested and time.monotonic() >= count_due_s:
                # again only after RESEND_S: every MISSION_COUNT restarts the transfer, and the
                # streams' messages return from recv long before the first request comes
                count_due_s = time.monotonic() + self.RESEND_S
                self.conn.mav.mission_count_send(self.target_system, self.target_component,
                                                 len(vertices), MAV_MISSION_TYPE_FENCE)
            msg = self.recv(min(self.RESEND_S, max(0.0, deadline - time.monotonic())))
            if msg is None or getattr(msg, "mission_type", None) != MAV_MISSION_TYPE_FENCE:
                continue
            if msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                requested = True
                self._send_vertex(vertices, msg.seq)
            elif msg.get_type() == "MISSION_ACK":
                if msg.type != MAV_MISSION_ACCEPTED:
                    raise SitlError(f"{self.kind}: fence refused (MAV_MISSION_RESULT "
                                    f"{msg.type}; last STATUSTEXT: {self.last_statustext!r})")
                return
        raise SitlError(self._reason("fence upload not acknowledged", limit_s))

    def _send_vertex(self, vertices: Sequence[tuple[float, float]], seq: int) -> None:
        """Fence vertex ``seq`` as MISSION_ITEM_INT."""
        lat, lon = vertices[seq]
        self.conn.mav.mission_item_int_send(
            self.target_system, self.target_component, seq, MAV_FRAME_GLOBAL,
            MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION, 0, 0, len(vertices), 0, 0, 0,
            round(lat * 1e7), round(lon * 1e7), 0.0, MAV_MISSION_TYPE_FENCE)


def _truth_lla(msg: Any) -> tuple[float, float, float]:
    """lat, lon (deg) and alt (m AMSL) of a SIM_STATE or HIL_STATE_QUATERNION."""
    if msg.get_type() == "SIM_STATE":
        return msg.lat_int / 1e7, msg.lon_int / 1e7, float(msg.alt)
    return msg.lat / 1e7, msg.lon / 1e7, msg.alt / 1000


def _close(a: float, b: float) -> bool:
    """True when two parameter values agree (to float32's precision)."""
    return abs(a - b) <= 1e-5 * max(1.0, abs(b))


# ---------------------------------------------------------------------------------------------
# A flight, prepared


@dataclasses.dataclass
class Flight:
    """A SITL vehicle hovering for the onboard node, with the ground station's link to it."""

    sitl: SitlProcess
    gcs: GroundStation
    ready_s: float
    """From process start to ready to arm, s."""
    takeoff_s: float
    """From the takeoff command to hovering at altitude (held for 1 s), s."""

    @property
    def node_url(self) -> str:
        """Where the onboard node connects (see :attr:`SitlProcess.node_url`)."""
        return self.sitl.node_url

    def close(self) -> bool:
        """Close the ground station's link and stop the firmware; True if it had to be
        killed."""
        with contextlib.suppress(Exception):
            self.gcs.close()
        return self.sitl.stop()

    def __enter__(self) -> Flight:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def prepare_flight(kind: str, params: Mapping[str, float] | None = None,
                   altitude_m: float = 3.0,
                   fence: Sequence[tuple[float, float]] | None = None,
                   firmware: str | Path | None = None, boot_speedup: float = 10.0,
                   fly_speedup: float = 1.0, instance: int | None = None,
                   keep_workdir: bool = False) -> Flight:
    """Boot SITL firmware of ``kind``, configure it, arm and take off to ``altitude_m``, and
    return the :class:`Flight` hovering there: ArduCopter in GUIDED, PX4 in AUTO.LOITER (the
    node asks for OFFBOARD itself).

    ``params`` (on top of the bench parameters) are set at boot and checked. ArduCopter boots
    at ``boot_speedup`` until ready to arm, then flies at ``fly_speedup``; ``fence``: an
    inclusion polygon as (north_m, east_m) vertices from home, uploaded before arming (e.g.
    :func:`square_fence`, for ArduCopter's ``PRX1_TYPE = 10``; tested on ArduCopter only).
    The ground station's link stays open in the flight (:attr:`Flight.gcs`) and sends its
    HEARTBEAT only while it is read. Nothing is left running on failure.
    """
    if _checked_kind(kind) == "ardupilot":
        boot = {**ARDUPILOT_BENCH_PARAMS, **(params or {})}
        sitl: SitlProcess = ArduCopterSitl(firmware, boot, boot_speedup, instance, keep_workdir)
    else:
        boot = {**PX4_BENCH_PARAMS, "MIS_TAKEOFF_ALT": altitude_m, **(params or {})}
        sitl = Px4Sitl(firmware, boot, instance, keep_workdir)
    gcs: GroundStation | None = None
    try:
        gcs = GroundStation(sitl.gcs_url, kind, sitl.check_alive)
        gcs.wait_heartbeat()
        if kind == "ardupilot":
            gcs.request_streams(ARDUPILOT_STREAMS_HZ)
        gcs.check_params(boot)
        gcs.request_truth()
        if fence:
            gcs.upload_fence(fence)
        gcs.wait_ready_to_arm()
        ready_s = time.monotonic() - sitl.started_s
        if kind == "ardupilot":
            gcs.set_speedup(fly_speedup)
            gcs.set_mode("GUIDED")
        gcs.arm()
        t0 = time.monotonic()
        gcs.takeoff(altitude_m)
        gcs.wait_hover(altitude_m, mode="GUIDED" if kind == "ardupilot" else "AUTO.LOITER")
        return Flight(sitl, gcs, ready_s, time.monotonic() - t0)
    except BaseException:
        if gcs is not None:
            gcs.close()
        sitl.stop()
        raise


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m sim_device.sitl KIND [PATH]``: fly a SITL vehicle to 3 m and report."""
    args = list(sys.argv[1:] if argv is None else argv)
    kind = args[0] if args else "ardupilot"
    try:
        firmware = find_autopilots(args[1] if len(args) > 1 else None, kind)
        with prepare_flight(kind, firmware=firmware) as flight:
            print(f"{kind} instance {flight.sitl.instance}: ready to arm after "
                  f"{flight.ready_s:.1f} s, hovering {flight.takeoff_s:.1f} s after arming; "
                  f"node url {flight.node_url}")
    except (SitlNotFound, SitlError) as error:
        print(error, file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
