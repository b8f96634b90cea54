"""Model-predictive ergodic trajectory optimisation over an information map's coefficients.

Each replan asks the map provider for the newest coefficients ``phi_k`` and optimises the next
``horizon`` states so that the whole trajectory (the states already flown, with forgetting, plus
the plan) is ergodic with respect to the map: it minimises

    J(u) = E(c(past + x(u))) / E_0 - w_i mean_t ratio(x_t) + w_b sum_t (d_t / step)^2
           + w_u sum_t (u_t / u_max)^2

where ``E`` is the ergodic metric and ``ratio`` the map reconstructed from its coefficients over
its uniform level (``onboard.planning.objectives``), ``E_0`` the metric of an empty trajectory
(a per-map scale), ``d_t`` how far state ``t`` lies outside the field shrunk by ``margin_m`` (a
quadratic barrier) and ``u`` the controls.

Limits hold by construction. The vehicle flies at ``speed_mps``; the controls are the change of
travel direction per step, bounded by ``turn_rate_dps * step_s`` (default: unbounded, a
multicopter), and for the FOV sensor the change of sensor heading per step, bounded by
``yaw_rate_dps * step_s`` (a multicopter points its antennas independently of its travel
direction, and the FOV measurement depends on where they point, so the heading is optimised with
the path). L-BFGS-B keeps the increments inside their bounds; the positions are finally
projected onto the field (a non-expansive projection, so no step grows). For the bearing sensor
the yaw follows the track within the yaw-rate limit (the sensor ignores it).

The rollout ``x_t = x_0 + v dt sum_{tau <= t} (cos theta_tau, sin theta_tau)``,
``theta_t = theta_0 + sum_{sigma <= t} u_sigma`` makes the gradient two reverse cumulative sums
of ``dJ/dx`` (see ``rollout_gradient``).

Several starts are ranked by ``J`` (the previous plan shifted to now; straight lines in 8
directions, or arcs when the turn is bounded; for FOV each with the heading held or scanning at
the full yaw rate) and the best is refined. Past states come from the previous plan: the
planner assumes the waypoints up to the one nearest the current pose were flown.

Defaults (memory 0.8 per step, info weight 1, horizon 10, replan every step, 25 objective
evaluations) were chosen by ``onboard evaluate-search`` runs; see the issue 4 report.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize

from onboard.fourier import CosineBasis, Se2Basis
from onboard.geometry import Grid
from onboard.planning.base import Waypoint
from onboard.planning.objectives import R2Objective, Se2Objective, radial_table
from onboard.sensors import Pose, Sensor


def rollout(x0: np.ndarray, theta0: float, turns: np.ndarray, step_m: float) -> np.ndarray:
    """Positions (T, 2) after each step; step ``t`` heads ``theta0 + sum_{s <= t} turns_s``."""
    theta = theta0 + np.cumsum(turns)
    steps = step_m * np.stack([np.cos(theta), np.sin(theta)], axis=1)
    return x0[None, :] + np.cumsum(steps, axis=0)


def rollout_gradient(theta0: float, turns: np.ndarray, step_m: float, g_pos: np.ndarray):
    """Chain rule through ``rollout``: ``dJ/dturns`` (T,) from ``dJ/dpositions`` (T, 2)."""
    theta = theta0 + np.cumsum(turns)
    # dx_t/dtheta_tau = step (-sin, cos) theta_tau for t >= tau.
    tail = np.cumsum(g_pos[::-1], axis=0)[::-1]
    g_theta = step_m * (-np.sin(theta) * tail[:, 0] + np.cos(theta) * tail[:, 1])
    # dtheta_tau/dturn_sigma = 1 for tau >= sigma.
    return np.cumsum(g_theta[::-1])[::-1]


def barrier(positions: np.ndarray, lo: float, hi: float, step_m: float):
    """``sum ((lo - x)_+ / step)^2 + ((x - hi)_+ / step)^2`` and its gradient (T, 2)."""
    below = np.maximum(lo - positions, 0.0) / step_m
    above = np.maximum(positions - hi, 0.0) / step_m
    value = float((below**2 + above**2).sum())
    return value, 2.0 * (above - below) / step_m


class ErgodicPlanner:
    """Ergodic MPC for any modality; the basis of the map provider decides R^2 (bearing, RSSI)
    or SE(2) (FOV)."""

    name = "ergodic"

    def __init__(
        self,
        grid: Grid,
        sensor: Sensor,
        mapper,
        *,
        horizon: int = 10,
        replan_every: int = 1,
        step_s: float = 1.0,
        speed_mps: float = 5.0,
        turn_rate_dps: float | None = None,
        yaw_rate_dps: float = 45.0,
        memory: float = 0.8,
        history: int = 150,
        margin_m: float = 2.0,
        barrier_weight: float = 10.0,
        control_weight: float = 1e-3,
        max_iter: int = 30,
        max_fun: int = 25,
        arcs: int = 5,
        info_weight: float = 1.0,
    ):
        if horizon < 1:
            raise ValueError(f"ergodic horizon must be >= 1 step, got {horizon!r}")
        if not 0.0 <= memory <= 1.0:
            raise ValueError(f"ergodic memory must be in [0, 1], got {memory!r}")
        self.grid = grid
        self.sensor = sensor
        self.mapper = mapper
        self.horizon = int(horizon)
        if not 1 <= replan_every <= horizon:
            raise ValueError(f"ergodic replan_every must be in [1, horizon], got {replan_every!r}")
        self.replan_every = int(replan_every)
        self.step_s = float(step_s)
        self.step_m = float(speed_mps) * self.step_s
        # None: the travel direction may change freely (a multicopter); the yaw stays limited.
        self.max_turn = (
            math.pi
            if turn_rate_dps is None
            else min(math.radians(turn_rate_dps) * self.step_s, math.pi)
        )
        self.max_yaw = math.radians(yaw_rate_dps) * self.step_s
        self.memory = float(memory)
        self.history = int(history)
        self.margin_m = float(margin_m)
        self.barrier_weight = float(barrier_weight)
        self.control_weight = float(control_weight)
        self.max_iter = int(max_iter)
        self.max_fun = int(max_fun)
        self.arcs = int(arcs)
        self.info_weight = float(info_weight)
        basis = mapper.basis
        if sensor.modality == "fov":
            if not isinstance(basis, Se2Basis):
                raise ValueError("the FOV sensor needs a map provider with an SE(2) basis")
            self._table = radial_table(basis)
        elif not isinstance(basis, CosineBasis):
            raise ValueError(f"the {sensor.modality} sensor needs a map provider with an R^2 "
                             "cosine basis")
        self.fov = sensor.modality == "fov"
        self.reset()

    def reset(self) -> None:
        """Forget the flown trajectory and the previous plan (a new search)."""
        self._past: list[tuple[float, float, float]] = []
        self._prev_states: np.ndarray | None = None  # (T, 3): north, east, yaw_rad
        self._prev_controls: np.ndarray | None = None  # (T, 1 or 2)
        self._travel = None  # travel direction of the last flown step, rad

    # -- bookkeeping of the flown trajectory -------------------------------------------------

    def _absorb_previous_plan(self, pose: Pose) -> int:
        """Append the previous plan's states up to the one nearest ``pose``; steps flown."""
        if self._prev_states is None:
            return 0
        d = np.hypot(self._prev_states[:, 0] - pose.north_m, self._prev_states[:, 1] - pose.east_m)
        k = int(np.argmin(d))
        if d[k] > self.step_m:
            return 0
        # The nearest one is the current pose itself, appended by plan().
        for s in self._prev_states[:k]:
            self._past.append((float(s[0]), float(s[1]), float(s[2])))
        if k >= 1:
            a, b = (self._prev_states[k - 1], self._prev_states[k])
            self._travel = math.atan2(b[1] - a[1], b[0] - a[0])
        elif self._past:
            a = self._past[-1]
            self._travel = math.atan2(pose.east_m - a[1], pose.north_m - a[0])
        return k + 1

    def _past_arrays(self):
        past = np.array(self._past[-self.history :], dtype=float).reshape(-1, 3)
        age = np.arange(len(past))[::-1]
        return past, self.memory**age

    # -- the optimisation --------------------------------------------------------------------

    def _states(self, x0, theta0, yaw0, u):
        T = self.horizon
        pos = rollout(x0, theta0, u[:T], self.step_m)
        if self.fov:
            yaw = yaw0 + np.cumsum(u[T:])
        else:
            yaw = np.zeros(T)  # along track, set after the optimisation (the sensor ignores it)
        return np.column_stack([pos, yaw])

    def _along_track(self, x0, yaw0, positions):
        """Yaw following the travel direction within the yaw-rate limit, rad."""
        yaw = np.empty(len(positions))
        prev_pos, prev_yaw = x0, yaw0
        for t, p in enumerate(positions):
            d = p - prev_pos
            want = math.atan2(d[1], d[0]) if math.hypot(d[0], d[1]) > 1e-9 else prev_yaw
            turn = (want - prev_yaw + math.pi) % (2 * math.pi) - math.pi
            prev_yaw = prev_yaw + max(-self.max_yaw, min(self.max_yaw, turn))
            yaw[t], prev_pos = prev_yaw, p
        return yaw

    def _cost(self, u, objective, x0, theta0, yaw0):
        T = self.horizon
        states = self._states(x0, theta0, yaw0, u)
        e, g_state = objective.value_grad(states)  # already E / E_0 - info term
        lo, hi = self.margin_m, self.grid.size_m - self.margin_m
        b, g_b = barrier(states[:, :2], lo, hi, self.step_m)
        limits = self._limits()
        j = e + self.barrier_weight * b
        j += self.control_weight * float(((u / limits) ** 2).sum())
        g_pos = g_state[:, :2] + self.barrier_weight * g_b
        grad = np.empty_like(u)
        grad[:T] = rollout_gradient(theta0, u[:T], self.step_m, g_pos)
        if self.fov:
            grad[T:] = np.cumsum(g_state[::-1, 2])[::-1]
        grad += 2.0 * self.control_weight * u / limits**2
        return j, grad

    def _value(self, u, objective, x0, theta0, yaw0) -> float:
        """``J`` without its gradient (cheaper: ranks the starts)."""
        states = self._states(x0, theta0, yaw0, u)
        lo, hi = self.margin_m, self.grid.size_m - self.margin_m
        b = barrier(states[:, :2], lo, hi, self.step_m)[0]
        j = objective.value(states) + self.barrier_weight * b
        return j + self.control_weight * float(((u / self._limits()) ** 2).sum())

    def _limits(self):
        T = self.horizon
        if self.fov:
            return np.concatenate([np.full(T, self.max_turn), np.full(T, self.max_yaw)])
        return np.full(T, self.max_turn)

    def _starts(self, theta_free: bool, heading0: float):
        """Initial controls ``(theta0, u)``: straight lines in 8 directions when the travel
        direction is free, else arcs of constant turn from ``heading0``; for the FOV sensor
        each with the heading held, or turning at the full rate either way (scanning)."""
        T = self.horizon
        if theta_free:
            paths = [(float(th), 0.0) for th in np.linspace(0, 2 * math.pi, 8, endpoint=False)]
        else:
            rates = np.linspace(-1.0, 1.0, self.arcs) * self.max_turn if self.arcs > 1 else [0.0]
            paths = [(heading0, float(rate)) for rate in rates]
        spins = (-self.max_yaw, 0.0, self.max_yaw) if self.fov else (0.0,)
        starts = []
        for th, rate in paths:
            for spin in spins:
                u = np.zeros(2 * T if self.fov else T)
                u[:T] = rate
                if self.fov:
                    u[T:] = spin
                starts.append((th, u))
        return starts

    def plan(self, belief: np.ndarray, pose: Pose) -> list[Waypoint]:
        phi_k = self.mapper.coefficients(belief)
        if self.fov:
            objective = Se2Objective(self._table, phi_k, self.info_weight)
        else:
            objective = R2Objective(self.mapper.basis, phi_k, self.info_weight)
        shift = self._absorb_previous_plan(pose)
        self._past.append((pose.north_m, pose.east_m, math.radians(pose.yaw_deg)))
        past, weights = self._past_arrays()
        objective.set_past(past, weights)

        x0 = np.array([pose.north_m, pose.east_m])
        yaw0 = math.radians(pose.yaw_deg)
        free = self.max_turn >= math.pi
        heading0 = self._travel if self._travel is not None else yaw0
        theta_known = self._travel is not None or not self.fov
        candidates = self._starts(theta_free=free or not theta_known, heading0=heading0)
        if self._prev_controls is not None and shift > 0 and self._travel is not None:
            u = np.zeros_like(candidates[0][1])
            T = self.horizon
            prev = self._prev_controls
            keep = max(T - shift, 0)
            u[:keep] = prev[shift : shift + keep, 0]
            if self.fov:
                u[T : T + keep] = prev[shift : shift + keep, 1]
            candidates.append((heading0, u))

        limits = self._limits()
        best = None
        for th, u in candidates:
            j = self._value(u, objective, x0, th, yaw0)
            if best is None or j < best[0]:
                best = (j, th, u)
        _, theta0, u0 = best
        bounds = list(zip(-limits, limits, strict=True))
        theta0_free = not theta_known and not free
        if theta0_free:
            # With no known travel direction the first turn is free.
            bounds[0] = (-math.pi, math.pi)
        res = minimize(
            self._cost,
            u0,
            args=(objective, x0, theta0, yaw0),
            jac=True,
            method="L-BFGS-B",
            bounds=bounds,
            options={"maxiter": self.max_iter, "maxfun": self.max_fun},
        )
        u = res.x if res.fun <= best[0] else u0
        states = self._states(x0, theta0, yaw0, u)
        states[:, 0] = np.clip(states[:, 0], 0.0, self.grid.size_m)
        states[:, 1] = np.clip(states[:, 1], 0.0, self.grid.size_m)
        if not self.fov:
            states[:, 2] = self._along_track(x0, yaw0, states[:, :2])
        T = self.horizon
        self._prev_states = states
        self._prev_controls = np.column_stack([u[:T], u[T:]]) if self.fov else u[:T, None]
        if theta0_free:
            self._travel = None  # learnt from the flown steps at the next replan
        self.last_result = res
        return [
            Waypoint(
                float(s[0]),
                float(s[1]),
                float(np.mod(math.degrees(s[2]), 360.0)),
                (t + 1) * self.step_s,
            )
            for t, s in enumerate(states)
        ]
