"""The autopilot's velocity response, identified online from the node's own set points and the
velocity the autopilot reports (SPEC §9 "Response", issue 29; docs/method.md, "Lag").

The model, per horizontal body axis: the velocity follows the command after a dead time ``L``
with a first-order lag ``tau`` and a gain ``K``, ``tau v'(t) + v(t) = K u(t - L)``. On the SITL
logs of ArduCopter and PX4 a second-order form fitted 1-9 % better (docs/method.md shows the
residuals), not enough to carry another parameter.

What the guard needs of it is :meth:`ResponseEstimator.in_flight_m`: how far the vehicle will
still travel if every command from now on is zero, ``D = K int_{t-L}^{t} u + tau v(t)`` (the
commands sent but not yet acting, and the lag's own travel; exact for the model). Building the
boundary from the view at ``p + D`` makes the vehicle's rest point obey Lemma 1: the virtual
vehicle ``p + D`` tracks the command perfectly.

Identification (pure: times are passed in, no I/O, bounded work): the integrated model
``int v = K C(s - L) - tau v + c`` (``C`` the running integral of the command, exact for a
command held between steps) is linear in ``K``, ``tau`` and ``c`` for each dead time on a
grid, so every window of ``WINDOW_S`` in which the command moved at least ``EXCITATION_MPS``
adds its centred sums to running ones (forgetting ``FORGET`` per window). The dead time is,
of those whose residual is within ``CONSERVE`` of the least, the slowest; the model is
*confident* once it has seen ``CONFIDENT_AFTER_S`` of excited data, explains the recent
windows within ``CONFIDENT_FIT_ERROR`` and has settled; until then, and as soon as the
recent windows are explained worse, the guard flies the conservative :data:`PRIOR`. A
confident axis flies the slowest of its windows' models of the last ``HOLD_S``. A window
costs ``O(grid x samples)``, at most one per ``FIT_EVERY_S`` whatever the rate.
:class:`Drift` measures how the reported position moves apart from the reported velocity (an
estimator's inconsistency, which the guard treats as motion that goes on for the response
time).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

AXES = 2
"""Horizontal body axes identified: x (forward) and y (left)."""
DEAD_TIME_MAX_S = 1.0
DEAD_TIME_STEP_S = 0.02
DEAD_TIMES_S = np.arange(0.0, DEAD_TIME_MAX_S + 0.5 * DEAD_TIME_STEP_S, DEAD_TIME_STEP_S)
"""The dead times tried (s)."""
TAU_MIN_S, TAU_MAX_S = 0.005, 3.0
GAIN_MIN, GAIN_MAX = 0.5, 2.0
CONSERVE = 0.1
"""A dead time whose residual is within this fraction of the least is as good as the best."""
WINDOW_S = 4.0
"""s of velocity samples in one identification window."""
FIT_EVERY_S = 0.5
EXCITATION_MPS = 0.1
"""A window identifies an axis only when its command moved at least this much (peak to peak)
and the velocity at least half of it."""
MIN_WINDOW_SAMPLES = 15
FORGET = 0.95
"""Weight left to the running sums per new excited window (about 7 windows' memory, so a
changed vehicle is followed within some 5 s of excited flight)."""
CONFIDENT_AFTER_S = 1.5
CONFIDENT_FIT_ERROR = 0.35
SETTLED = 0.15
CHANGED = 0.1
"""A confident model whose dead time or time constant moved by more than this fraction (and
2 guard periods' worth) since it was last reported counts as changed (logged again)."""
HOLD_S = 5.0
"""s over which a confident axis flies the slowest of its windows' models (by ``L + tau``),
not only the latest: from one window to the next the estimate scatters beyond ``MARGIN``
(on PX4 SIH beside a CPU burner, ``L + tau`` fell from 0.6 to 0.2 s within 3 s of the ramp to
d_sf, where the velocity showed 0.5-0.9 s), and the slower is the safe one."""
LOST_AFTER = 3
"""Excited windows in a row that the model does not explain (fit error above twice
``CONFIDENT_FIT_ERROR``) before it loses its confidence and the prior is flown again."""


@dataclasses.dataclass(frozen=True)
class AxisModel:
    """One axis: dead time and time constant (s), and the gain from the command to how the
    reported position moves (1: it moves as commanded; PX4 SIH's estimate moved some 10 %
    further than its own velocity said)."""

    dead_time_s: float
    tau_s: float
    gain: float = 1.0

    @property
    def lag_s(self) -> float:
        """``L + tau``: how far the velocity lags a ramp, s."""
        return self.dead_time_s + self.tau_s


PRIOR = AxisModel(0.4, 0.7)
"""The model flown until the identification is confident: above the slowest firmware measured
(ArduCopter 4.7 and PX4 1.16 SITL identified L 0.20-0.26 s, tau 0.37-0.46 s, ``L + tau``
0.6-0.66 s), by some half. Too slow a model is safe (the vehicle stops short, then creeps to
``d_sf`` as the prediction shrinks with its speed); too fast a one is not."""


MARGIN = 1.2
"""An identified dead time and time constant are flown this much larger: within ``MARGIN - 1``
of the truth the prediction stays conservative (docs/method.md, Lag: the bound)."""


def _margined(model: AxisModel) -> AxisModel:
    return AxisModel(model.dead_time_s * MARGIN, model.tau_s * MARGIN, model.gain)


@dataclasses.dataclass(frozen=True)
class ResponseModel:
    """The response the guard flies on every axis (the identified one once confident, else
    the prior): dead time and time constant (s), the fit error (RMS residual over RMS
    excitation of the recent excited windows, 0 = exact), the excited velocity samples it was
    fitted on, whether it is confident (``False``: the prior), each horizontal axis' own
    model (x, y), and the gain."""

    dead_time_s: float
    tau_s: float
    fit_error: float
    samples: int
    confident: bool
    axes: tuple[AxisModel, ...]
    gain: float = 1.0

    @property
    def flown(self) -> AxisModel:
        """The one model the guard flies on every axis."""
        return AxisModel(self.dead_time_s, self.tau_s, self.gain)

    @property
    def prior(self) -> bool:
        """True while the guard flies the prior."""
        return not self.confident

    def summary(self) -> dict[str, object]:
        """JSON-ready, as the node's summary carries it (``autopilot.response``)."""
        return {"dead_time_s": round(self.dead_time_s, 4), "tau_s": round(self.tau_s, 4),
                "gain": round(self.gain, 4),
                "fit_error": round(self.fit_error, 4) if math.isfinite(self.fit_error) else None,
                "samples": self.samples,
                "confident": self.confident, "prior": self.prior,
                "axes": [{"dead_time_s": round(a.dead_time_s, 4), "tau_s": round(a.tau_s, 4),
                          "gain": round(a.gain, 4)} for a in self.axes]}

    def line(self) -> str:
        """The node's log line for it."""
        axes = ", ".join(f"{n} L {a.dead_time_s:.3f} s tau {a.tau_s:.3f} s gain {a.gain:.2f}"
                         for n, a in zip("xy", self.axes, strict=False))
        if not self.confident:
            return (f"response: prior (dead time {self.dead_time_s:.2f} s, time constant "
                    f"{self.tau_s:.2f} s) until the autopilot's is identified")
        return (f"response: identified dead time {self.dead_time_s:.3f} s, time constant "
                f"{self.tau_s:.3f} s ({axes}; fit error {self.fit_error:.2f}, "
                f"{self.samples} samples)")


class _Ring:
    """A fixed-capacity ring of rows (time, values): appended one at a time, read in order."""

    def __init__(self, capacity: int, width: int) -> None:
        self.data = np.zeros((capacity, 1 + width))
        self.count = 0

    def append(self, t_s: float, values: np.ndarray) -> None:
        row = self.count % self.data.shape[0]
        self.data[row, 0] = t_s
        self.data[row, 1:] = values
        self.count += 1

    def rows(self) -> np.ndarray:
        """Every row held, oldest first (a copy)."""
        n = self.data.shape[0]
        if self.count <= n:
            return self.data[: self.count].copy()
        k = self.count % n
        return np.concatenate([self.data[k:], self.data[:k]])

    def clear(self) -> None:
        self.count = 0


GAP_S = 0.3
"""s between two readings (or commands) beyond which what came before is not fitted across
(the node or the link stalled: SIGSTOP, a starved machine)."""


def _after_gap(ring: _Ring, t_s: float) -> bool:
    """True when the ring's newest row is more than ``GAP_S`` before ``t_s``."""
    if ring.count == 0:
        return False
    return t_s - ring.data[(ring.count - 1) % ring.data.shape[0], 0] > GAP_S


def command_integral(t_cmd: np.ndarray, u_cmd: np.ndarray, at_s: np.ndarray) -> np.ndarray:
    """The running integral (m) of a command held from each of its times ``t_cmd`` (s, rising)
    to the next, values ``u_cmd`` (n, axes), at the times ``at_s`` (any shape; before the first
    command the integral is 0, after the last it keeps growing at the last value); shape
    ``at_s.shape + (axes,)``."""
    dt = np.diff(t_cmd)
    knots = np.vstack([np.zeros((1, u_cmd.shape[1])), np.cumsum(u_cmd[:-1] * dt[:, None], 0)])
    x = np.asarray(at_s, dtype=float)
    k = np.clip(np.searchsorted(t_cmd, x, side="right") - 1, 0, len(t_cmd) - 1)
    since = np.maximum(x - t_cmd[k], 0.0)
    return knots[k] + u_cmd[k] * since[..., None]


def simulated(t_cmd: np.ndarray, u_cmd: np.ndarray, s: np.ndarray, v0: float,
              model: AxisModel) -> np.ndarray:
    """The model's velocity at the times ``s`` (s, rising) for one axis's command (held from
    each of ``t_cmd``, values ``u_cmd`` (n,)), starting at ``v0`` at ``s[0]`` (and holding it
    until the first command acts). Exact for the model, since the delayed command is piecewise
    constant: each command adds its step ``u (e^{-(s - b')^+/tau} - e^{-(s - b)^+/tau})``
    over the interval ``[b, b')`` in which it acts (only decaying exponentials: no overflow
    however long the window)."""
    tau = model.tau_s
    b = t_cmd + model.dead_time_s  # when each command starts acting
    if b[0] > s[0]:  # before the first command acts, the vehicle holds its velocity
        b, u_cmd = np.concatenate([[s[0]], b]), np.concatenate([[v0 / model.gain], u_cmd])
    first = max(int(np.searchsorted(b, s[0], side="right")) - 1, 0)
    last = max(int(np.searchsorted(b, s[-1], side="right")), first + 1)
    b, u = b[first:last].copy(), u_cmd[first:last]
    b[0] = s[0]
    ends = np.append(b[1:], np.inf)

    def decay(since: np.ndarray) -> np.ndarray:
        return np.exp(-np.maximum(since, 0.0) / tau)

    steps = decay(s[:, None] - ends[None, :]) - decay(s[:, None] - b[None, :])
    return v0 * decay(s - s[0]) + model.gain * (steps @ u)


def _grid() -> np.ndarray:
    return np.zeros(DEAD_TIMES_S.size)


@dataclasses.dataclass
class _AxisSums:
    """One axis's running sums over the excited windows of the integrated model
    ``y = gain c - tau v``, every term centred in its window (``y`` the distance moved, ``c``
    the command's integral ``dead time`` earlier, ``v`` the velocity): ``sum c^2``,
    ``sum c v``, ``sum c y`` for each dead time of the grid, and ``sum v^2``, ``sum v y``,
    ``sum y^2``."""

    cc: np.ndarray = dataclasses.field(default_factory=_grid)
    cv: np.ndarray = dataclasses.field(default_factory=_grid)
    cy: np.ndarray = dataclasses.field(default_factory=_grid)
    vv: float = 0.0
    vy: float = 0.0
    yy: float = 0.0
    excited_s: float = 0.0
    samples: int = 0
    windows: int = 0
    residual: float = 0.0
    spread: float = 0.0

    def add(self, c: np.ndarray, v: np.ndarray, y: np.ndarray) -> None:
        """Fold in one window: ``c`` (grid, n), ``v`` and ``y`` (n), all centred."""
        for name, value in (("cc", np.sum(c * c, 1)), ("cv", c @ v), ("cy", c @ y),
                            ("vv", float(v @ v)), ("vy", float(v @ y)), ("yy", float(y @ y))):
            setattr(self, name, FORGET * getattr(self, name) + value)
        self.windows += 1

    def misfit(self, residual_ms: float, spread_ms: float) -> float:
        """Fold in a window's mean square residual and spread; the window's own fit error."""
        self.residual = FORGET * self.residual + residual_ms
        self.spread = FORGET * self.spread + spread_ms
        return math.sqrt(residual_ms / spread_ms)

    @property
    def fit_error(self) -> float:
        """RMS residual over RMS spread of the recent excited windows (forgetting as the
        sums): 0 the model is exact, 1 it explains nothing; NaN before a window."""
        return math.sqrt(self.residual / self.spread) if self.spread > 0.0 else math.nan

    def estimate(self) -> AxisModel | None:
        """The dead time (refined between grid points), with its gain and time constant:
        of those whose residual is within ``CONSERVE`` of the least, the one with the largest
        ``L + tau`` (a ramp's lag), since the data cannot tell them apart and the slower is
        the safe one (on exact data, the least squares one); None while no dead time of the
        grid gives a time constant and a gain in their bounds."""
        det = self.cc * self.vv - self.cv**2
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            # a singular dead time gives inf or NaN here; ``ok`` masks it out of ``resid``
            gain = (self.vv * self.cy - self.cv * self.vy) / det
            tau = (self.cv * self.cy - self.cc * self.vy) / det
            ok = (det > 1e-12 * np.maximum(self.cc * self.vv, 1e-300)) & (tau > 0.0) & (
                gain >= GAIN_MIN) & (gain <= GAIN_MAX)
            resid = np.where(ok, self.yy - self.cy * gain + self.vy * tau, np.inf)
        best = float(np.min(resid))
        if not math.isfinite(best):
            return None
        # of the dead times the data cannot tell from the best, the slowest model
        alike = resid <= best + CONSERVE * max(best, 0.0) + 1e-12
        k = int(np.argmax(np.where(alike, DEAD_TIMES_S + tau, -np.inf)))
        dead = float(DEAD_TIMES_S[k])
        if 0 < k < DEAD_TIMES_S.size - 1 and np.all(np.isfinite(resid[k - 1 : k + 2])):
            r0, r1, r2 = resid[k - 1 : k + 2]
            curve = r0 - 2.0 * r1 + r2
            if curve > 0.0:
                dead += float(np.clip(0.5 * (r0 - r2) / curve, -0.5, 0.5)) * DEAD_TIME_STEP_S
        t = float(np.interp(dead, DEAD_TIMES_S[ok], tau[ok]))
        g = float(np.interp(dead, DEAD_TIMES_S[ok], gain[ok]))
        return AxisModel(dead, float(np.clip(t, TAU_MIN_S, TAU_MAX_S)), g)


class ResponseEstimator:
    """The online identification: fed each guard step's command and each new velocity reading
    (body frame, m/s, times on the node's clock in s), it keeps the model the guard flies
    (:meth:`model`) and the distance the vehicle still has in flight (:meth:`in_flight_m`)."""

    def __init__(self, rate_hz: float, prior: AxisModel = PRIOR) -> None:
        self.prior = prior
        history_s = WINDOW_S + DEAD_TIME_MAX_S + 1.0
        capacity = math.ceil(history_s * rate_hz) + 8
        self._commands = _Ring(capacity, 3)
        self._velocities = _Ring(capacity, AXES)
        self._sums = [_AxisSums() for _ in range(AXES)]
        self._identified: list[AxisModel | None] = [None] * AXES
        self._confident = [False] * AXES
        self._previous: list[AxisModel | None] = [None] * AXES
        self._misfits = [0] * AXES
        self._recent: list[list[tuple[float, AxisModel]]] = [[] for _ in range(AXES)]
        self._next_fit_s = -math.inf
        self._counted_to_s = -math.inf
        self.windows = 0
        self.fits = 0

    def command(self, t_s: float, u_body: np.ndarray) -> None:
        """The command sent at ``t_s`` (held until the next; after a gap of ``GAP_S`` the
        history restarts, as after :meth:`pause`)."""
        if _after_gap(self._commands, t_s):
            self.pause()
        self._commands.append(t_s, np.asarray(u_body, dtype=float).reshape(3))

    def velocity(self, t_s: float, v_body: np.ndarray) -> None:
        """A new velocity reading at ``t_s`` (body, m/s); identifies when a window is due."""
        if _after_gap(self._velocities, t_s):
            self.pause()
        self._velocities.append(t_s, np.asarray(v_body, dtype=float)[:AXES])
        if t_s >= self._next_fit_s:
            self._next_fit_s = t_s + FIT_EVERY_S
            self._fit(t_s)

    def pause(self) -> None:
        """The autopilot does not fly our commands (not in OFFBOARD / GUIDED, on the ground,
        unheard): what was held cannot be fitted across the gap, so it is dropped; what was
        learnt is kept."""
        self._commands.clear()
        self._velocities.clear()

    def in_flight_m(self, t_s: float, v_body: np.ndarray,
                    drift_body: np.ndarray | None = None) -> np.ndarray:
        """The body-frame distance (m, 3) the vehicle will still travel after ``t_s`` if every
        command from then on is zero, under the model flown (an identified one with its
        ``MARGIN``, a gain below 1 taken as 1): ``gain int_{t-L}^{t} u + tau v``, plus
        ``(L + tau) w`` for a drift ``w`` (m/s) of the reported position apart from the
        reported velocity, which no command moves and which goes on, at worst, for as long
        as the vehicle takes to answer."""
        flown = self.flown()
        out = flown.tau_s * np.asarray(v_body, dtype=float).reshape(3)
        if drift_body is not None:
            out += flown.lag_s * np.asarray(drift_body, dtype=float)
        rows = self._commands.rows()
        if rows.shape[0]:
            t, u = rows[:, 0], rows[:, 1:]
            at = np.array([t_s, t_s - flown.dead_time_s])
            now, before = command_integral(t, u, at)
            out += max(flown.gain, 1.0) * (now - before)
        return out

    def flown(self) -> AxisModel:
        """The model :meth:`in_flight_m` predicts with: :meth:`model`'s, with its ``MARGIN``
        once identified."""
        model = self.model()
        return _margined(model.flown) if model.confident else model.flown

    def model(self) -> ResponseModel:
        """The model the guard flies now: one for every axis (so that the predicted rest
        point lies along the vehicle's motion, whatever axis it was identified on), the
        slower of the confident axes' dead times, time constants and gains; the prior while
        no axis is confident. ``axes`` keeps each horizontal axis' own (its prior until it is
        confident)."""
        held = [self._held(a) for a in range(AXES)]
        confident = [m for m, c in zip(held, self._confident, strict=True)
                     if c and m is not None]
        axes = tuple(m if c and m is not None else self.prior
                     for m, c in zip(held, self._confident, strict=True))
        flown = AxisModel(max(a.dead_time_s for a in confident), max(a.tau_s for a in confident),
                          max(a.gain for a in confident)) if confident else self.prior
        counted = [s for s, c in zip(self._sums, self._confident, strict=True)
                   if c or not confident]
        errors = [s.fit_error for s in counted if math.isfinite(s.fit_error)]
        return ResponseModel(flown.dead_time_s, flown.tau_s, max(errors) if errors else math.nan,
                             sum(s.samples for s in counted), bool(confident), axes, flown.gain)

    def _held(self, a: int) -> AxisModel | None:
        """Axis ``a``'s model to fly: the slowest (by ``L + tau``) of those its windows gave
        in the last ``HOLD_S`` while it was confident, else its latest (None before one)."""
        return max((m for _, m in self._recent[a]), key=lambda m: m.lag_s,
                   default=self._identified[a])

    def _window(self, t_s: float) -> tuple[np.ndarray, ...]:
        """The latest window: reading times, velocities and distances moved since the first
        (their integral; horizontal), command times and values; the readings start
        ``DEAD_TIME_MAX_S`` after the first command held, so every dead time of the grid has
        its command."""
        cmd = self._commands.rows()
        rows = self._velocities.rows()
        if cmd.shape[0]:
            rows = rows[rows[:, 0] > max(t_s - WINDOW_S, cmd[0, 0] + DEAD_TIME_MAX_S)]
        else:
            rows = rows[:0]
        s, v = rows[:, 0], rows[:, 1:]
        moved = np.concatenate([np.zeros((1, AXES)), np.cumsum(
            0.5 * (v[1:] + v[:-1]) * np.diff(s)[:, None], axis=0)])[: s.size]
        return s, v, moved, cmd[:, 0], cmd[:, 1 : 1 + AXES]

    def _fit(self, t_s: float) -> None:
        s, v, moved, tc, uc = self._window(t_s)
        if s.size < MIN_WINDOW_SAMPLES or tc.size < 2:
            return
        self.fits += 1
        span = uc[tc >= s[0] - DEAD_TIME_MAX_S]
        excited = (np.ptp(span, axis=0) >= EXCITATION_MPS) & (
            np.ptp(v, axis=0) >= 0.5 * EXCITATION_MPS)
        if not np.any(excited):
            return
        self.windows += 1
        c = command_integral(tc, uc, s[None, :] - DEAD_TIMES_S[:, None])  # (grid, n, axes)
        c = c - c.mean(axis=1, keepdims=True)
        vc = v - v.mean(axis=0)
        y = moved - moved.mean(axis=0)
        fresh = s > self._counted_to_s
        new_s = float(s[-1] - max(s[0], self._counted_to_s)) if np.any(fresh) else 0.0
        self._counted_to_s = float(s[-1])
        for a in np.flatnonzero(excited):
            sums = self._sums[a]
            sums.add(c[:, :, a], vc[:, a], y[:, a])
            sums.excited_s += new_s
            sums.samples += int(np.count_nonzero(fresh))
            self._update_axis(int(a), s, v[:, a], tc, uc[:, a])

    def _update_axis(self, a: int, s: np.ndarray, v: np.ndarray, tc: np.ndarray,
                     uc: np.ndarray) -> None:
        """Re-estimate axis ``a`` after a new window, and judge its confidence: enough excited
        data, settled, the dead time inside the grid, and the recent windows explained
        (``CONFIDENT_FIT_ERROR``). It is lost as soon as the recent windows are explained worse
        than that, or after ``LOST_AFTER`` windows in a row explained far worse (a changed
        vehicle, whose sums still hold the old one's windows)."""
        sums = self._sums[a]
        model = sums.estimate()
        if model is None:
            return
        window_error = sums.misfit(*squares(model, s, v, tc, uc))
        error = sums.fit_error
        previous = self._identified[a]
        self._identified[a] = model
        settled = previous is not None and abs(model.lag_s - previous.lag_s) <= (
            SETTLED * previous.lag_s + DEAD_TIME_STEP_S)
        enough = self._sums[a].excited_s >= CONFIDENT_AFTER_S
        inside = model.dead_time_s < DEAD_TIME_MAX_S - DEAD_TIME_STEP_S
        if not error <= CONFIDENT_FIT_ERROR:  # NaN too
            self._confident[a] = False
            self._misfits[a] = 0
        elif enough and settled and inside:
            self._confident[a] = True
            self._misfits[a] = 0
        elif window_error > 2.0 * CONFIDENT_FIT_ERROR:
            self._misfits[a] += 1
            if self._misfits[a] >= LOST_AFTER:
                self._confident[a] = False
        else:
            self._misfits[a] = 0
        now_s = float(s[-1])
        if self._confident[a]:
            self._recent[a] = [(t, m) for t, m in self._recent[a] if t > now_s - HOLD_S]
            self._recent[a].append((now_s, model))
        else:
            self._recent[a] = []


def squares(model: AxisModel, s: np.ndarray, v: np.ndarray, tc: np.ndarray,
            uc: np.ndarray) -> tuple[float, float]:
    """The mean square of the model's velocity residual over a window, and of the velocity's
    own variation there (at least ``(EXCITATION_MPS / 2)^2``: a window the vehicle barely
    moved in is not judged on its noise alone)."""
    predicted = simulated(tc, uc, s, float(v[0]), model)
    spread = max(float(np.mean((v - v.mean()) ** 2)), (0.5 * EXCITATION_MPS) ** 2)
    return float(np.mean((v - predicted) ** 2)), spread


DRIFT_WINDOW_S = 0.3
"""s over which the drift of the reported position from the reported velocity is averaged."""
DRIFT_MAX_MPS = 0.5
"""The most drift believed (m/s); more is clipped to it."""
JUMP_M = 0.1
"""m the position may move beyond the velocity between two readings before it counts as a
jump (an estimator reset), which restarts the drift's window."""


class Drift:
    """How fast the reported position moves apart from the reported velocity (m/s, world
    frame): over the last ``DRIFT_WINDOW_S``, the distance the position moved less the
    velocity's integral, over the time. An estimator's position and velocity need not agree
    (PX4 SIH's LOCAL_POSITION_NED: 0.15 m/s RMS over 0.25 s, up to 0.35 m/s; ArduCopter's
    0.02; docs/method.md), and the ranges a guard keeps are measured from the position."""

    def __init__(self, rate_hz: float) -> None:
        self._ring = _Ring(math.ceil(DRIFT_WINDOW_S * rate_hz) + 8, 6)
        self._square_sum = 0.0
        self._count = 0
        self.jumps = 0

    def reading(self, t_s: float, p_world_m: np.ndarray, v_world_mps: np.ndarray) -> None:
        """A reading at ``t_s``: position (m) and velocity (m/s), both world frame (after a
        gap of ``GAP_S``, the window restarts)."""
        p, v = np.asarray(p_world_m, float).reshape(3), np.asarray(v_world_mps, float).reshape(3)
        if _after_gap(self._ring, t_s) or self._jumped(t_s, p, v):
            self.clear()
        self._ring.append(t_s, np.concatenate([p, v]))
        w = self.velocity(t_s)
        if w is not None:
            self._square_sum += float(w[:2] @ w[:2])
            self._count += 1

    def _jumped(self, t_s: float, p: np.ndarray, v: np.ndarray) -> bool:
        """True (and counted) when the position moved ``JUMP_M`` further than the velocity
        since the last reading: the estimator reset or re-anchored its position, a step
        that does not go on (the ranges show it at once), not a drift."""
        if self._ring.count == 0:
            return False
        last = self._ring.data[(self._ring.count - 1) % self._ring.data.shape[0]]
        flown = 0.5 * (v + last[4:]) * (t_s - last[0])
        if float(np.linalg.norm(p - last[1:4] - flown)) <= JUMP_M:
            return False
        self.jumps += 1
        return True

    @property
    def rms_mps(self) -> float:
        """The horizontal drift's RMS over every reading so far (m/s; NaN before one)."""
        return math.sqrt(self._square_sum / self._count) if self._count else math.nan

    def clear(self) -> None:
        self._ring.clear()

    def velocity(self, t_s: float) -> np.ndarray | None:
        """The drift (m/s, 3) over the readings of the last ``DRIFT_WINDOW_S`` before
        ``t_s``; None with fewer than 3 of them or spanning less than half the window."""
        rows = self._ring.rows()
        rows = rows[rows[:, 0] > t_s - DRIFT_WINDOW_S - 1e-9]
        if rows.shape[0] < 3 or rows[-1, 0] - rows[0, 0] < 0.5 * DRIFT_WINDOW_S:
            return None
        t, p, v = rows[:, 0], rows[:, 1:4], rows[:, 4:]
        flown = np.sum(0.5 * (v[1:] + v[:-1]) * np.diff(t)[:, None], axis=0)
        w = (p[-1] - p[0] - flown) / (t[-1] - t[0])
        size = float(np.linalg.norm(w))
        return w if size <= DRIFT_MAX_MPS else w * (DRIFT_MAX_MPS / size)


def changed(old: ResponseModel | None, new: ResponseModel, step_s: float) -> bool:
    """True when ``new`` is worth a new log line after ``old``: the first, a change of
    confidence, or a dead time or time constant moved by more than ``CHANGED`` (and more than
    ``step_s``)."""
    if old is None or old.confident != new.confident:
        return True
    for a, b in zip(old.axes, new.axes, strict=True):
        for x, y in ((a.dead_time_s, b.dead_time_s), (a.tau_s, b.tau_s)):
            if abs(y - x) > max(CHANGED * x, step_s):
                return True
    return False
