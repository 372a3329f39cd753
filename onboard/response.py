"""The autopilot's velocity response, identified online from the node's own set points and the
velocity the autopilot reports (SPEC §9 "Response", issue 29; docs/method.md, "Lag").

The model, per horizontal body axis: the velocity follows the command after a dead time ``L``
with a first-order lag ``tau``, ``tau v'(t) + v(t) = u(t - L)``. On the SITL logs of ArduCopter
and PX4 a second-order form fitted about 5 % better (docs/method.md shows the residuals), not
enough to carry a third parameter.

What the guard needs of it is :meth:`ResponseEstimator.in_flight_m`: how far the vehicle will
still travel if every command from now on is zero, ``D = int_{t-L}^{t} u + tau v(t)`` (the
commands sent but not yet acting, and the lag's own travel; exact for the model). Building the
boundary from the ranges that far ahead makes the vehicle's final position obey Lemma 1 (the
virtual vehicle ``p + D`` tracks the command perfectly).

Identification (pure: times are passed in, no I/O, bounded work): the integrated model
``tau v(s) + int v = C(s - L) + c`` (``C`` the running integral of the command, exact for a
command held between steps) is linear in ``tau`` and ``c`` for each dead time on a grid, so
every window of ``WINDOW_S`` in which the command moved at least ``EXCITATION_MPS`` adds its
sums to running ones (forgetting ``FORGET`` per window); the dead time is the grid's least
squares (refined between grid points), ``tau`` follows. A window costs ``O(grid x samples)``,
at most one per ``FIT_EVERY_S``, whatever the rate. The model is *confident* once it has
seen ``CONFIDENT_AFTER_S`` of excited data, explains the latest window within
``CONFIDENT_FIT_ERROR`` and has settled (``L + tau`` within ``SETTLED`` of the window
before); until then the guard flies the conservative :data:`PRIOR`.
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
EXP_SPAN = 200.0
"""Time constants a cumulative exponential sum may span (``e^200`` is far from overflow)."""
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
LOST_AFTER = 3
"""Excited windows in a row that the model does not explain (fit error above twice
``CONFIDENT_FIT_ERROR``) before it loses its confidence and the prior is flown again."""


@dataclasses.dataclass(frozen=True)
class AxisModel:
    """One axis: dead time and time constant (s)."""

    dead_time_s: float
    tau_s: float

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
    return AxisModel(model.dead_time_s * MARGIN, model.tau_s * MARGIN)


@dataclasses.dataclass(frozen=True)
class ResponseModel:
    """The response the guard flies (the identified one once confident, else the prior): the
    larger dead time and time constant of the axes (s, what the node logs and reports), the
    fit error (RMS residual over RMS excitation of the latest excited window, 0 = exact), the
    excited velocity samples it was fitted on, whether it is confident (``False``: the prior),
    and the per-axis models in use (x, y)."""

    dead_time_s: float
    tau_s: float
    fit_error: float
    samples: int
    confident: bool
    axes: tuple[AxisModel, ...]

    @property
    def prior(self) -> bool:
        """True while the guard flies the prior."""
        return not self.confident

    def summary(self) -> dict[str, object]:
        """JSON-ready, as the node's summary carries it (``autopilot.response``)."""
        return {"dead_time_s": round(self.dead_time_s, 4), "tau_s": round(self.tau_s, 4),
                "fit_error": round(self.fit_error, 4), "samples": self.samples,
                "confident": self.confident, "prior": self.prior,
                "axes": [{"dead_time_s": round(a.dead_time_s, 4), "tau_s": round(a.tau_s, 4)}
                         for a in self.axes]}

    def line(self) -> str:
        """The node's log line for it."""
        axes = ", ".join(f"{n} L {a.dead_time_s:.3f} s tau {a.tau_s:.3f} s"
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
    constant: ``v(s) = e^{-(s - s0)/tau} (v0 + int_{s0}^{s} e^{(r - s0)/tau} u(r - L) dr /
    tau)``, by cumulative sums (windows longer than ``EXP_SPAN`` time constants are cut into
    pieces that short, so ``e^x`` stays finite)."""
    tau = model.tau_s
    pieces = max(1, math.ceil(float(s[-1] - s[0]) / (EXP_SPAN * tau)))
    if pieces > 1:
        out = np.empty_like(s)
        bounds = np.linspace(float(s[0]), float(s[-1]), pieces + 1)
        k0, v_start = 0, v0
        for end in bounds[1:]:
            k1 = int(np.searchsorted(s, end, side="right"))
            part = simulated(t_cmd, u_cmd, s[k0:k1], v_start, model)
            out[k0:k1] = part
            k0, v_start = k1 - 1, float(part[-1])
        return out
    b = t_cmd + model.dead_time_s  # when each command starts acting
    if b[0] > s[0]:  # before the first command acts, the vehicle holds its velocity
        b, u_cmd = np.concatenate([[s[0]], b]), np.concatenate([[v0], u_cmd])
    first = max(int(np.searchsorted(b, s[0], side="right")) - 1, 0)
    last = max(int(np.searchsorted(b, s[-1], side="right")), first + 1)
    b, u = b[first:last].copy(), u_cmd[first:last]
    b[0] = s[0]
    e_b = np.exp((b - s[0]) / tau)
    knots = np.concatenate([[0.0], np.cumsum(u[:-1] * np.diff(e_b))])
    k = np.clip(np.searchsorted(b, s, side="right") - 1, 0, len(b) - 1)
    e_s = np.exp((s - s[0]) / tau)
    return (v0 + knots[k] + u[k] * (e_s - e_b[k])) / e_s


@dataclasses.dataclass
class _AxisSums:
    """One axis's running sums over the excited windows: for each dead time of the grid, the
    centred ``sum x^2`` (shared), ``sum x y`` and ``sum y^2`` of ``y = tau x``."""

    xx: float = 0.0
    xy: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(DEAD_TIMES_S.size))
    yy: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(DEAD_TIMES_S.size))
    excited_s: float = 0.0
    samples: int = 0
    windows: int = 0

    def add(self, xx: float, xy: np.ndarray, yy: np.ndarray) -> None:
        self.xx = FORGET * self.xx + xx
        self.xy = FORGET * self.xy + xy
        self.yy = FORGET * self.yy + yy
        self.windows += 1

    def estimate(self) -> AxisModel | None:
        """The least-squares dead time (refined between grid points) and its time constant;
        None while no dead time of the grid gives a positive one."""
        if self.xx <= 0.0:
            return None
        tau = self.xy / self.xx
        resid = np.where(tau > 0.0, self.yy - self.xy * tau, np.inf)
        k = int(np.argmin(resid))
        if not math.isfinite(resid[k]):
            return None
        dead, t = float(DEAD_TIMES_S[k]), float(tau[k])
        if 0 < k < DEAD_TIMES_S.size - 1 and np.all(np.isfinite(resid[k - 1 : k + 2])):
            r0, r1, r2 = resid[k - 1 : k + 2]
            curve = r0 - 2.0 * r1 + r2
            if curve > 0.0:
                shift = float(np.clip(0.5 * (r0 - r2) / curve, -0.5, 0.5))
                dead += shift * DEAD_TIME_STEP_S
                t = float(np.interp(dead, DEAD_TIMES_S, tau))
        return AxisModel(dead, float(np.clip(t, TAU_MIN_S, TAU_MAX_S)))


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
        self._fit_error = math.nan
        self._next_fit_s = -math.inf
        self._counted_to_s = -math.inf
        self.windows = 0
        self.fits = 0

    def command(self, t_s: float, u_body: np.ndarray) -> None:
        """The command sent at ``t_s`` (held until the next)."""
        self._commands.append(t_s, np.asarray(u_body, dtype=float).reshape(3))

    def velocity(self, t_s: float, v_body: np.ndarray) -> None:
        """A new velocity reading at ``t_s``; identifies when a window is due."""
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

    def in_flight_m(self, t_s: float, v_body: np.ndarray) -> np.ndarray:
        """The body-frame distance (m, 3) the vehicle will still travel after ``t_s`` if every
        command from then on is zero: per axis ``int_{t-L}^{t} u + tau v`` under the model
        flown, an identified one with its ``MARGIN`` (the vertical axis under the slower
        horizontal one's)."""
        model = self.model()
        axes = tuple(_margined(a) if c else a for a, c in zip(model.axes, self._confident,
                                                               strict=True))
        per_axis = (*axes, max(axes, key=lambda a: a.lag_s))
        dead = np.array([a.dead_time_s for a in per_axis])
        out = np.array([a.tau_s for a in per_axis]) * np.asarray(v_body, dtype=float).reshape(3)
        rows = self._commands.rows()
        if rows.shape[0]:
            t, u = rows[:, 0], rows[:, 1:]
            now = command_integral(t, u, np.array([t_s]))[0]
            before = np.diagonal(command_integral(t, u, t_s - dead))
            out += now - before
        return out

    def model(self) -> ResponseModel:
        """The model the guard flies now."""
        axes = tuple(m if c and m is not None else self.prior
                     for m, c in zip(self._identified, self._confident, strict=True))
        confident = any(self._confident)
        used = [a for a, c in zip(axes, self._confident, strict=True) if c] or list(axes)
        samples = sum(s.samples for s, c in zip(self._sums, self._confident, strict=True)
                      if c) if confident else sum(s.samples for s in self._sums)
        return ResponseModel(max(a.dead_time_s for a in used), max(a.tau_s for a in used),
                             self._fit_error, samples, confident, axes)

    def _window(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The latest window: velocity times and values (horizontal), command times and
        values; the velocities start ``DEAD_TIME_MAX_S`` after the first command held, so
        every dead time of the grid has its command."""
        cmd = self._commands.rows()
        vel = self._velocities.rows()
        if cmd.shape[0] == 0:
            return vel[:0, 0], vel[:0, 1:], cmd[:, 0], cmd[:, 1 : 1 + AXES]
        vel = vel[vel[:, 0] > max(t_s - WINDOW_S, cmd[0, 0] + DEAD_TIME_MAX_S)]
        return vel[:, 0], vel[:, 1:], cmd[:, 0], cmd[:, 1 : 1 + AXES]

    def _fit(self, t_s: float) -> None:
        s, v, tc, uc = self._window(t_s)
        if s.size < MIN_WINDOW_SAMPLES or tc.size < 2:
            return
        self.fits += 1
        span = uc[tc >= s[0] - DEAD_TIME_MAX_S]
        excited = (np.ptp(span, axis=0) >= EXCITATION_MPS) & (
            np.ptp(v, axis=0) >= 0.5 * EXCITATION_MPS)
        if not np.any(excited):
            return
        self.windows += 1
        x_int = np.concatenate([np.zeros((1, AXES)), np.cumsum(
            0.5 * (v[1:] + v[:-1]) * np.diff(s)[:, None], axis=0)])
        c = command_integral(tc, uc, s[None, :] - DEAD_TIMES_S[:, None])  # (grid, n, axes)
        y = c - x_int[None]
        x = v - v.mean(axis=0)
        y = y - y.mean(axis=1, keepdims=True)
        fresh = s > self._counted_to_s
        new_s = float(s[-1] - max(s[0], self._counted_to_s)) if np.any(fresh) else 0.0
        self._counted_to_s = float(s[-1])
        errors = []
        for a in np.flatnonzero(excited):
            sums = self._sums[a]
            sums.add(float(x[:, a] @ x[:, a]), y[:, :, a] @ x[:, a], np.sum(y[:, :, a] ** 2, 1))
            sums.excited_s += new_s
            sums.samples += int(np.count_nonzero(fresh))
            errors.append(self._update_axis(int(a), s, v[:, a], tc, uc[:, a]))
        self._fit_error = max(errors)

    def _update_axis(self, a: int, s: np.ndarray, v: np.ndarray, tc: np.ndarray,
                     uc: np.ndarray) -> float:
        """Re-estimate axis ``a`` after a new window; its fit error on that window."""
        model = self._sums[a].estimate()
        if model is None:
            return math.inf
        error = fit_error(model, s, v, tc, uc)
        previous = self._identified[a]
        self._identified[a] = model
        settled = previous is not None and abs(model.lag_s - previous.lag_s) <= (
            SETTLED * previous.lag_s + DEAD_TIME_STEP_S)
        enough = self._sums[a].excited_s >= CONFIDENT_AFTER_S
        inside = model.dead_time_s < DEAD_TIME_MAX_S - DEAD_TIME_STEP_S
        if enough and settled and inside and error <= CONFIDENT_FIT_ERROR:
            self._confident[a] = True
            self._misfits[a] = 0
        elif error > 2.0 * CONFIDENT_FIT_ERROR:
            self._misfits[a] += 1
            if self._misfits[a] >= LOST_AFTER:
                self._confident[a] = False
        return error


def fit_error(model: AxisModel, s: np.ndarray, v: np.ndarray, tc: np.ndarray,
              uc: np.ndarray) -> float:
    """RMS of the model's velocity residual over the window, over the RMS of the velocity's
    own variation there (0: the model is exact; 1: it explains nothing)."""
    predicted = simulated(tc, uc, s, float(v[0]), model)
    spread = float(np.sqrt(np.mean((v - v.mean()) ** 2)))
    return float(np.sqrt(np.mean((v - predicted) ** 2))) / max(spread, 0.5 * EXCITATION_MPS)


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
