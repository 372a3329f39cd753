"""``haptic plot``: PNG plots of a session recording (:mod:`haptic.recorder`), like the paper's
figures: clearance, set points and energies over time, and the session's health."""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from haptic.errors import UserError
from haptic.recorder import JSON_CHANNELS, SESSION_METADATA

MCAP_MAGIC = b"\x89MCAP0\r\n"


@dataclasses.dataclass
class Recording:
    """The decoded messages of a recording per topic (in log-time order) and the master's
    clock at its start (s, None when not recorded)."""

    messages: dict[str, list[dict[str, Any]]]
    started_s: float | None

    def t0(self) -> float:
        """The time plots count from, s: the start of the session, else the first message."""
        if self.started_s is not None:
            return self.started_s
        first = [m[0]["t"] for m in self.messages.values() if m]
        return min(first) if first else 0.0


def _one_line(exc: BaseException) -> str:
    """The first line of an exception's text (its type when it has none)."""
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def _float_or_none(text: str | None) -> float | None:
    """A finite number from a metadata string, else None."""
    try:
        value = float(text) if text is not None else math.nan
    except ValueError:
        return None
    return value if math.isfinite(value) else None


def _read_indexed(fh: BinaryIO) -> Recording:
    """A finished recording, through its summary and index."""
    from mcap.reader import make_reader

    reader = make_reader(fh)
    messages: dict[str, list[dict[str, Any]]] = {topic: [] for topic in JSON_CHANNELS}
    for _schema, channel, message in reader.iter_messages(topics=list(JSON_CHANNELS)):
        messages[channel.topic].append(json.loads(message.data))
    started = None
    for meta in reader.iter_metadata():
        if meta.name == SESSION_METADATA:
            started = _float_or_none(meta.metadata.get("started_s"))
    return Recording(messages, started)


def _read_linear(fh: BinaryIO) -> Recording:
    """Whatever an unfinished recording (the master killed before closing it) holds, read
    front to back up to the first damaged record."""
    from mcap.records import Channel, Message, Metadata
    from mcap.stream_reader import StreamReader

    messages: dict[str, list[dict[str, Any]]] = {topic: [] for topic in JSON_CHANNELS}
    topics: dict[int, str] = {}
    started = None
    with contextlib.suppress(Exception):
        for record in StreamReader(fh).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                topic = topics.get(record.channel_id)
                if topic in messages:
                    messages[topic].append(json.loads(record.data))
            elif isinstance(record, Metadata) and record.name == SESSION_METADATA:
                started = _float_or_none(record.metadata.get("started_s"))
    for found in messages.values():
        found.sort(key=lambda m: m.get("t", 0.0))
    return Recording(messages, started)


def read_recording(path: str | Path) -> Recording:
    """Every message of the recording's channels, JSON-decoded (an unfinished recording up to
    where it ends); a one-line UserError when the file is missing or is not an MCAP recording."""
    try:
        import mcap  # noqa: F401
    except ImportError:
        raise UserError(
            "haptic plot needs the mcap package: pip install 'ebsm-haptics[plot]'"
        ) from None
    p = Path(path)
    if not p.exists():
        raise UserError(f"{p}: no such file")
    if not p.is_file():
        raise UserError(f"{p}: not a file")
    try:
        with p.open("rb") as fh:
            if fh.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                raise UserError(f"{p}: not an MCAP recording")
            fh.seek(0)
            try:
                rec = _read_indexed(fh)
            except Exception as exc:
                fh.seek(0)
                rec = _read_linear(fh)
                if not rec.messages["/telemetry"]:
                    raise UserError(
                        f"{p}: not a readable MCAP recording ({_one_line(exc)})"
                    ) from None
    except OSError as exc:
        raise UserError(f"{p}: cannot read: {exc.strerror or exc}") from None
    if not rec.messages["/telemetry"]:
        raise UserError(f"{p}: no /telemetry messages: not a haptic session recording")
    return rec


def _get(message: dict[str, Any], key: str) -> Any:
    """``message[a][b]`` for a key ``"a.b"``; None where missing."""
    value: Any = message
    for part in key.split("."):
        if not isinstance(value, dict):
            return None
        value = value.get(part)
    return value


def series(messages: list[dict[str, Any]], key: str, index: int | None = None) -> np.ndarray:
    """One field of every message as floats (NaN where missing); ``index`` picks a vector's
    component."""
    out = np.full(len(messages), np.nan)
    for i, m in enumerate(messages):
        v = _get(m, key)
        if index is not None:
            v = v[index] if isinstance(v, list) and len(v) > index else None
        if isinstance(v, bool | int | float):
            out[i] = float(v)
    return out


def _times(messages: list[dict[str, Any]], t0: float) -> np.ndarray:
    """The messages' times from ``t0``, s."""
    return series(messages, "t") - t0


def _has(a: np.ndarray) -> bool:
    """True when a series holds at least one number."""
    return bool(np.isfinite(a).any())


def _no_data(ax: Any, text: str) -> None:
    """A grey note in the middle of an empty panel."""
    ax.text(0.5, 0.5, text, transform=ax.transAxes, ha="center", va="center", color="0.4")


def _distance_panel(ax: Any, rec: Recording, t0: float) -> None:
    """Clearance (the vehicle's own, else the scan's nearest return), else penetration."""
    veh = rec.messages["/vehicle"]
    bnd = rec.messages["/boundary"]
    tel = rec.messages["/telemetry"]
    clearance = series(veh, "clearance_m")
    least = series(veh, "min_clearance_m")
    nearest = series(bnd, "nearest.lambda_m")
    plotted = False
    if _has(clearance):
        ax.plot(_times(veh, t0), clearance, label="clearance (vehicle)")
        plotted = True
    elif _has(least):
        ax.plot(_times(veh, t0), least, label="least clearance so far (vehicle)")
        plotted = True
    if _has(nearest):
        ax.plot(_times(bnd, t0), nearest, ls=":", label=r"nearest return $\lambda$ (scan)")
        plotted = True
    if plotted:
        d_sf = series(bnd, "d_sf_m")
        if _has(d_sf):
            d = float(np.nanmax(d_sf))
            ax.axhline(d, color="tab:red", ls="--", lw=1, label=r"$d_{sf}$")
            ax.axhline((math.sqrt(2) - 1) * d, color="tab:gray", ls=":", lw=1,
                       label=r"$(\sqrt{2}-1)\,d_{sf}$ (Lemma 2)")
        ax.set_ylabel("distance [m]")
        ax.set_ylim(bottom=0.0)
        return
    ax.plot(_times(tel, t0), series(tel, "penetration_m") * 1e3,
            label="handle beyond the E-DKB")
    ax.set_ylabel("penetration [mm]")


def _velocity_panel(ax: Any, rec: Recording, t0: float) -> None:
    """``v_ref`` and ``v*`` along body x and y."""
    sp = rec.messages["/setpoint"] or rec.messages["/telemetry"]
    t = _times(sp, t0)
    for i, (axis, ls) in enumerate((("x", "-"), ("y", "--"))):
        ax.plot(t, series(sp, "v_ref", i), ls=ls, color="tab:blue",
                label=rf"user set point $v_{{ref,{axis}}}$")
        ax.plot(t, series(sp, "v_star", i), ls=ls, color="tab:orange",
                label=rf"modulated set point $v^*_{{{axis}}}$")
    ax.axhline(0.0, color="k", lw=0.5)
    ax.set_ylabel("velocity (body) [m/s]")


def _energy_panel(ax: Any, rec: Recording, t0: float) -> None:
    """``E_p``, ``E_k_hat`` and ``E_d`` of the binding bearing, J."""
    tel = rec.messages["/telemetry"]
    t = _times(tel, t0)
    ax.plot(t, series(tel, "energies.E_p"), label=r"$E_p$")
    ax.plot(t, series(tel, "energies.E_k_hat"), label=r"$\hat E_k$")
    ax.plot(t, series(tel, "energies.E_d"), ls="--", label=r"$E_d$")
    ax.set_ylabel("energy [J]")


def _health_panels(ax: Any, rec: Recording, t0: float) -> None:
    """Loop rate, device counters, link latency, link counters."""
    tel = rec.messages["/telemetry"]
    link = rec.messages["/link"]
    t = _times(tel, t0)
    rate = series(tel, "loop.rate_hz")
    ax[0].plot(t, rate, label="loop rate (last 64 ticks)")
    degraded = series(tel, "degraded") > 0.5
    if degraded.any():
        ax[0].fill_between(t, 0, 1, where=degraded, color="tab:red", alpha=0.15,
                           transform=ax[0].get_xaxis_transform(), label="degraded")
    ax[0].set_ylabel("rate [Hz]")
    ax[0].ticklabel_format(axis="y", useOffset=False)
    top = float(np.nanmax(rate)) if _has(rate) else 1.0
    ax[0].set_ylim(0.0, 1.1 * top if math.isfinite(top) and top > 0 else 1.0)
    most = 1.0
    for key, label in (("frames_bad", "frames bad"), ("faults", "faults"), ("lost", "lost"),
                       ("watchdog_trips", "watchdog trips")):
        counts = series(tel, f"device.{key}")
        ax[1].step(t, counts, where="post", label=label)
        most = max(most, float(np.nanmax(counts)) if _has(counts) else 0.0)
    ax[1].set_ylabel("device [count]")
    ax[1].set_ylim(0.0, 1.15 * most)
    ax[1].yaxis.get_major_locator().set_params(integer=True)
    if not link:
        for a in ax[2:]:
            _no_data(a, "no link in this recording")
        ax[2].set_ylabel("latency [us]")
        ax[3].set_ylabel("scans [count]")
        return
    tl = _times(link, t0)
    p50, p99 = series(link, "latency_us_p50"), series(link, "latency_us_p99")
    if _has(p50) or _has(p99):
        ax[2].plot(tl, p50, label="latency p50")
        ax[2].plot(tl, p99, ls="--", label="latency p99")
    else:
        _no_data(ax[2], "no latency measured (clocks not shared)")
    ax[2].set_ylabel("latency [us]")
    ax[3].plot(tl, series(link, "scans"), label="scans received")
    ax[3].plot(tl, series(link, "dropped"), label="scans dropped")
    ax[3].set_ylabel("scans [count]")
    ax[3].set_ylim(bottom=0.0)
    sent = ax[3].twinx()
    sent.plot(tl, series(link, "setpoints"), color="tab:gray", ls="--", label="set points sent")
    sent.set_ylabel("set points [count]")
    sent.set_ylim(bottom=0.0)
    sent.legend(loc="lower right", fontsize=8)
    ax[3].legend(loc="upper left", fontsize=8)


def _finish(fig: Any, ax: Any, title: str, png: Path) -> None:
    """Grids, legends, the title and the time axis; the figure saved and closed."""
    import matplotlib.pyplot as plt

    for a in ax:
        a.grid(True, alpha=0.3)
        if a.get_legend() is None and a.get_legend_handles_labels()[0]:
            a.legend(loc="best", fontsize=8)
    ax[-1].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    try:
        fig.savefig(png, dpi=110)
    except OSError as exc:
        raise UserError(f"{png}: cannot write: {exc.strerror or exc}") from None
    finally:
        plt.close(fig)


def plot_recording(path: str | Path, out_dir: str | Path) -> list[Path]:
    """``distance.png`` (clearance, set points, energies: three stacked panels like the
    paper's figures) and ``health.png`` (loop, device, link) of a recording in ``out_dir``."""
    try:
        import matplotlib
    except ImportError:
        raise UserError(
            "haptic plot needs matplotlib: pip install 'ebsm-haptics[plot]'"
        ) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rec = read_recording(path)
    t0 = rec.t0()
    out = Path(out_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{out}: cannot create: {exc.strerror or exc}") from None
    name = Path(path).name
    distance = out / "distance.png"
    fig, ax = plt.subplots(3, 1, figsize=(7.5, 8.0), sharex=True)
    _distance_panel(ax[0], rec, t0)
    _velocity_panel(ax[1], rec, t0)
    _energy_panel(ax[2], rec, t0)
    _finish(fig, ax, f"{name}: distance, set points, energies", distance)
    health = out / "health.png"
    fig, ax = plt.subplots(4, 1, figsize=(7.5, 9.0), sharex=True)
    _health_panels(ax, rec, t0)
    _finish(fig, ax, f"{name}: loop, device and link health", health)
    return [distance, health]
