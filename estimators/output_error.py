"""The output-error problem of the model fit: the residuals of simulated paths against the
logged ones over segments of the log, each after its best rigid motion, as least_squares
takes them (`fit.fit` runs the stages). The parameters are logs of their magnitudes, the yaw
ones per unit arm; the current and the command delay ride along."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np

from sim import CommandLaw, Scenario, VehicleParams, simulate_batch

@dataclass
class Prepared:
    """A log resampled for the fit: a regular grid, derived body velocities, noise levels."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    psi: np.ndarray
    a_p: np.ndarray
    a_s: np.ndarray
    u: np.ndarray
    v: np.ndarray
    r: np.ndarray
    du: np.ndarray
    dv: np.ndarray
    dr: np.ndarray
    dt: float
    sigma_pos: float
    sigma_psi: float
    measured_uv: bool
    # the commands as logged: the instants they change and the values from then on (exact
    # times, not rounded to the resampled grid: a 0.1 s error in a switch is a degree of yaw)
    cmd_t: np.ndarray
    cmd_ap: np.ndarray
    cmd_as: np.ndarray
    # grid samples with a logged position and heading within GAP_S: only these are compared
    valid: np.ndarray
    # smoothed position and heading (the restarts' start states), and the ground velocity
    # (their derivative), for u and v under another current
    xs: np.ndarray
    ys: np.ndarray
    ps: np.ndarray
    vn: np.ndarray
    ve: np.ndarray



# Free parameters of the output-error step, as logs of their magnitudes.
FREE = ("m_u", "m_v", "m_r", "X_u", "X_uu", "Y_v", "Y_vv", "N_r", "N_rr", "L")
# The yaw equation (6) divided by L: (m_r/L) r' = (m_uv/L) u v + (N_r/L) r + (N_rr/L)|r| r + F_p - F_s.
# The yaw parameters are fitted per unit arm, so that L alone moves along the one weak
# direction (it is felt only through the small m_uv u v term) instead of dragging three
# others along a curved valley.
PER_ARM = ("m_r", "N_r", "N_rr")
SIGNS = {"X_u": -1, "X_uu": -1, "Y_v": -1, "Y_vv": -1, "N_r": -1, "N_rr": -1}
FLOOR = {"X_u": 1e-4, "Y_v": 1e-3, "N_r": 1e-4, "X_uu": 1e-3, "Y_vv": 1e-3, "N_rr": 1e-4}



@numba.njit(cache=True, fastmath=False)
def _align(sx, sy, sp, ox, oy, op, tt, cn, ce, sigma_pos, sigma_psi, w):  # pragma: no cover (compiled)
    """Residuals of simulated paths through the water (sx, sy, sp: segments x samples)
    against the observed ones, after each segment's best rigid motion: 2-D Procrustes with
    the heading residuals in the same weighted least-squares sense, the current's drift
    (cn, ce) * tt, fixed in the world frame, added after the rotation. Samples of weight
    w = 0 (inside a gap of the log) take no part and get zero residuals. Returns
    (segments, 3, samples): north, east [m] and heading [rad], unweighted.

    Compiled because it runs once per residual vector, a dozen times per Jacobian, and
    in numpy its twenty passes over the arrays cost more than the simulation itself."""
    n_seg, n = sx.shape
    out = np.zeros((n_seg, 3, n))
    wp, wh = 1.0 / sigma_pos**2, 1.0 / sigma_psi**2
    two_pi = 2.0 * np.pi
    for k in range(n_seg):
        sw = msx = msy = mox = moy = mtt = 0.0
        for j in range(n):
            wj = w[k, j]
            sw += wj
            msx += wj * sx[k, j]
            msy += wj * sy[k, j]
            mox += wj * ox[k, j]
            moy += wj * oy[k, j]
            mtt += wj * tt[k, j]
        sw = max(sw, 1.0)
        msx /= sw
        msy /= sw
        mox /= sw
        moy /= sw
        mtt /= sw
        sc = ss = es = 0.0
        for j in range(n):
            wj = w[k, j]
            ax, ay = sx[k, j] - msx, sy[k, j] - msy
            dtc = tt[k, j] - mtt
            bx, by = ox[k, j] - mox - cn * dtc, oy[k, j] - moy - ce * dtc
            sc += wj * (ax * bx + ay * by)
            ss += wj * (ax * by - ay * bx)
            e = sp[k, j] - op[k, j]
            e -= two_pi * np.rint(e / two_pi)
            es += wj * e
        sc *= wp
        ss *= wp
        th = np.arctan2(ss, sc)
        for _ in range(4):  # Newton on f(th) = -2(sc cos th + ss sin th) + wh sum w (th + e)^2
            g = 2 * (sc * np.sin(th) - ss * np.cos(th)) + 2 * wh * (sw * th + es)
            h = 2 * (sc * np.cos(th) + ss * np.sin(th)) + 2 * wh * sw
            th = th - g / (h if h > 0 else 1.0)
        c, s_ = np.cos(th), np.sin(th)
        for j in range(n):
            wj = w[k, j]
            if wj == 0.0:
                continue
            ax, ay = sx[k, j] - msx, sy[k, j] - msy
            dtc = tt[k, j] - mtt
            bx, by = ox[k, j] - mox - cn * dtc, oy[k, j] - moy - ce * dtc
            e = sp[k, j] - op[k, j] + th
            e -= two_pi * np.rint(e / two_pi)
            out[k, 0, j] = wj * ((c * ax - s_ * ay) - bx)
            out[k, 1, j] = wj * ((s_ * ax + c * ay) - by)
            out[k, 2, j] = wj * e
    return out


class _Problem:
    """Residuals of the output-error fit for parameters theta = (log |p| for p in FREE,
    the yaw ones per unit arm, L left out when it is held; the current N and E [m/s]; the
    command delay [s]), on segments of the log, each compared
    after its best rigid motion (`_align`).

    Subclasses say how the paths through the water are simulated (`water_paths`); the
    current enters the kinematics (1)-(2) only, so it is added after the simulation and
    costs no run of its own, here or in the Jacobian."""

    def __init__(self, p: Prepared, K: float, idx: np.ndarray, arm: float | None = None):
        self.p, self.K, self.arm = p, K, arm
        self.free = FREE if arm is None else tuple(n for n in FREE if n != "L")
        g = len(self.free)
        self.CURRENT = slice(g, g + 2)
        self.idx = idx  # (segments, samples): the compared samples, indices into p.t
        self.obs_x, self.obs_y, self.obs_psi = p.x[idx], p.y[idx], p.psi[idx]
        self.tt = p.t[idx] - p.t[idx[:, :1]]
        self.w = p.valid[idx].astype(float)
        self.inv_sigma = np.array([1 / p.sigma_pos, 1 / p.sigma_pos, 1 / p.sigma_psi])[None, :, None]
        self._laws: dict[str, CommandLaw] = {}  # the logged commands shifted by a delay, by the delay's bits
        self._last: tuple[bytes, np.ndarray] | None = None  # fun's last theta and path, for jac's base run

    def theta0(self, vp: VehicleParams, cur: tuple[float, float]) -> np.ndarray:
        logs = {n: math.log(abs(getattr(vp, n))) for n in FREE}
        if self.arm is not None:
            logs["L"] = math.log(self.arm)
        for n in PER_ARM:
            logs[n] -= logs["L"]
        return np.r_[[logs[n] for n in self.free], cur[0], cur[1], 0.0]

    def unpack(self, th: np.ndarray) -> tuple[VehicleParams, tuple[float, float], float]:
        logs = dict(zip(self.free, th[:len(self.free)]))
        if self.arm is not None:
            logs["L"] = math.log(self.arm)
        for n in PER_ARM:
            logs[n] = logs[n] + logs["L"]
        # both ends clamped: a step of the optimiser far down a flat direction (the arm) must
        # not underflow a parameter to 0, which no model has
        vals = {name: SIGNS.get(name, 1) * math.exp(min(max(v, -30.0), 30.0)) for name, v in logs.items()}
        g = len(self.free)
        return VehicleParams(K=self.K, **vals), (float(th[g]), float(th[g + 1])), float(th[g + 2])

    def log_params_jacobian(self) -> np.ndarray:
        """d log|p| / d theta for p in self.free (rows) over theta's parameter part."""
        G = np.eye(len(self.free))
        if "L" in self.free:
            for n in PER_ARM:
                G[self.free.index(n), self.free.index("L")] = 1.0
        return G

    def model(self, th: np.ndarray) -> tuple[VehicleParams, CommandLaw]:
        """The vehicle and the logged commands `th`'s delay late. The runs of a Jacobian but
        one share a delay, so they share one law (and the simulator one copy of it)."""
        params, _, delay = self.unpack(th)
        key = delay.hex()
        law = self._laws.get(key)
        if law is None:
            if len(self._laws) >= 8:
                self._laws.clear()
            law = self._laws[key] = CommandLaw(self.p.cmd_t - delay, self.p.cmd_ap, self.p.cmd_as)
        return params, law

    def _batch(self, scenarios: list[Scenario], duration: float) -> np.ndarray:
        return simulate_batch(scenarios, duration, controller_rate=None, dt=min(0.1, self.p.dt),
                              output_rate=1.0 / self.p.dt, max_events=1).out

    def water_paths(self, thetas: list[np.ndarray]) -> np.ndarray:
        """(len(thetas), 3, segments, samples), C-contiguous: simulated x, y, psi with no
        current."""
        raise NotImplementedError

    def aligned(self, path: np.ndarray, cur: tuple[float, float]) -> np.ndarray:
        """Unweighted residuals (segments, 3, samples): north, east [m], heading [rad], of
        one run's path (3, segments, samples)."""
        return _align(path[0], path[1], path[2], self.obs_x, self.obs_y, self.obs_psi, self.tt,
                      float(cur[0]), float(cur[1]), self.p.sigma_pos, self.p.sigma_psi, self.w)

    def residuals_from(self, path: np.ndarray, cur: tuple[float, float]) -> np.ndarray:
        r = (self.aligned(path, cur) * self.inv_sigma).ravel()
        return np.where(np.isfinite(r), r, 1e3)

    def fun(self, th):
        path = self.water_paths([th])[0]
        self._last = (th.tobytes(), path)
        return self.residuals_from(path, self.unpack(th)[1])

    def jac(self, th):
        """Forward differences, every perturbed run in one parallel batch (the current's
        columns reuse the unperturbed run: it enters after the simulation). The unperturbed
        run is fun's last when that was at this theta (the optimiser asks for the Jacobian
        where it has just evaluated the residuals): a run's path does not depend on the
        batch it is simulated in."""
        steps = 1e-4 * np.maximum(1.0, np.abs(th))
        steps[-1] = 2e-3  # command delay [s]
        cur_i = range(th.size)[self.CURRENT]
        sim_i = [i for i in range(th.size) if i not in cur_i]
        eye = np.eye(th.size)
        perturbed = [th + eye[i] * steps[i] for i in sim_i]
        if self._last is not None and self._last[0] == th.tobytes():
            base_path, paths = self._last[1], self.water_paths(perturbed)
        else:
            runs = self.water_paths([th] + perturbed)
            base_path, paths = runs[0], runs[1:]
        cur = self.unpack(th)[1]
        base = self.residuals_from(base_path, cur)
        J = np.empty((base.size, th.size))
        for k, i in enumerate(sim_i):
            J[:, i] = (self.residuals_from(paths[k], cur) - base) / steps[i]
        for i in cur_i:
            J[:, i] = (self.residuals_from(base_path, self.unpack(th + eye[i] * steps[i])[1]) - base) / steps[i]
        return np.where(np.isfinite(J), J, 0.0)


class _WholeLog(_Problem):
    """One open-loop run of the logged commands through the whole log, cut into segments.

    The body velocities (u, v, r) of (4)-(6) depend on the commands alone, not on where the
    vehicle is or where it points, and they forget their initial value within seconds. So
    they are simulated once through the whole log from its first state: no segment starts
    from a velocity derived from noisy positions (which biased the drift, and so V_f, by
    2-6 %). What the integration of a slightly wrong model accumulates, the pose, is taken
    out per segment by the rigid motion."""

    def __init__(self, p: Prepared, K: float, segment_s: float, burn_s: float, arm: float | None = None):
        burn = int(round(burn_s / p.dt))  # the first state's error dies out in the burn
        usable = float(p.t[-1] - p.t[0]) - burn_s
        n_len = max(int(round(min(segment_s, usable) / p.dt)), 2)
        n_seg = max(int(usable // segment_s), 1)
        i0 = burn + n_len * np.arange(n_seg)
        super().__init__(p, K, np.clip(i0[:, None] + np.arange(n_len)[None, :], 0, p.t.size - 1), arm)
        self.nu0 = (float(p.u[0]), float(p.v[0]), float(p.r[0]))

    def water_paths(self, thetas):
        scen = []
        for th in thetas:
            params, law = self.model(th)
            scen.append(Scenario(params, law, start=(0.0, 0.0, float(self.p.psi[0])), nu0=self.nu0, t0=float(self.p.t[0])))
        out = self._batch(scen, float(self.p.t[-1] - self.p.t[0]))
        n_t = self.p.t.size
        if out.shape[1] < n_t:  # the grid's last sample fell just short: hold it
            out = np.concatenate([out, np.repeat(out[:, -1:], n_t - out.shape[1], axis=1)], axis=1)
        return np.ascontiguousarray(out[:, :, 1:4].transpose(0, 2, 1)[:, :, self.idx])


class _Restarts(_Problem):
    """Short segments, each simulated from the logged state at its start (smoothed position
    and heading, derived velocities), its first burn_s seconds not compared: the widest
    basin, but the start velocities carry the position noise."""

    def __init__(self, p: Prepared, K: float, segment_s: float, burn_s: float, arm: float | None = None):
        n_seg = int((p.t[-1] - p.t[0]) // segment_s)
        if n_seg < 1:
            n_seg, segment_s = 1, float(p.t[-1] - p.t[0])
        self.i0 = np.searchsorted(p.t, p.t[0] + segment_s * np.arange(n_seg))
        self.n_out = int(round(segment_s / p.dt))
        self.burn = int(round(burn_s / p.dt))
        idx = self.i0[:, None] + np.arange(self.burn, self.n_out + 1)[None, :]
        super().__init__(p, K, np.clip(idx, 0, p.t.size - 1), arm)
        self.starts = [((float(p.xs[i]), float(p.ys[i]), float(p.ps[i])), (float(p.u[i]), float(p.v[i]), float(p.r[i])))
                       for i in self.i0]

    def water_paths(self, thetas):
        scen = []
        for th in thetas:
            params, law = self.model(th)
            scen += [Scenario(params, law, start=s0, nu0=nu, t0=float(self.p.t[i])) for (s0, nu), i in zip(self.starts, self.i0)]
        out = self._batch(scen, self.n_out * self.p.dt)
        out = out.reshape(len(thetas), len(self.i0), out.shape[1], out.shape[2])
        return np.ascontiguousarray(out[:, :, self.burn:self.n_out + 1, 1:4].transpose(0, 3, 1, 2))


GROUPS = {"surge": ("m_u", "X_u", "X_uu"), "sway": ("m_v", "Y_v", "Y_vv"), "yaw": ("m_r", "N_r", "N_rr")}
FACTORS = (0.5, 0.71, 1.0, 1.41, 2.0)


def _grid_starts(short: _Problem, candidates: list[VehicleParams], cur0, keep: int = 3) -> list[np.ndarray]:
    """Starting points for the output error: each candidate with its surge, sway and yaw
    parameter groups scaled by factors of 0.5 to 2 (125 variants, costed in one batch);
    the `keep` cheapest. A vehicle far from MEDUSA otherwise lands in a wrong minimum."""
    import itertools

    thetas = []
    for c in candidates:
        base = short.theta0(c, cur0)
        for fs in itertools.product(FACTORS, repeat=3):
            th = base.copy()
            for f, names in zip(fs, GROUPS.values()):
                for n in names:
                    th[short.free.index(n)] += math.log(f)
            thetas.append(th)
    costs = []
    for i in range(0, len(thetas), 64):
        paths = short.water_paths(thetas[i:i + 64])
        for th, path in zip(thetas[i:i + 64], paths):
            costs.append(float(np.sum(short.residuals_from(path, short.unpack(th)[1]) ** 2)))
    order = np.argsort(costs)
    return [thetas[i] for i in order[:keep]]
