"""Numba kernels: the model (1)-(6), the laws, and a fixed-step RK4 integrator with exact
output sampling, zero-order-hold controllers and event location for continuous switching.

Pure numerics on arrays; `sim.simulate` wraps it. Never does I/O.
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit, prange

from .laws import LAW_COMMANDS, LAW_CONSTANT, LAW_DIRECTION, LAW_HOMING

# Indices into the parameter vector (sim.params.PARAM_NAMES order).
_L, _MU, _MV, _MR, _K, _XU, _XUU, _YV, _YVV, _NR, _NRR = range(11)

# Output columns.
OUT_COLS = ("t", "x", "y", "psi", "u", "v", "r", "a_p", "a_s")
N_OUT_COLS = 9
# Event columns: time, position, heading and the new switching sign (+1 high, -1 low).
EVENT_COLS = ("t", "x", "y", "psi", "mode")
N_EVENT_COLS = 5

STATUS_OK = 0
STATUS_EVENTS_TRUNCATED = 1
STATUS_DIVERGED = 2  # the state left the finite numbers (a model too stiff for the step, or a hostile one)

_EPS_T = 1e-9
# No fastmath anywhere: reassociation and contraction let LLVM order the arithmetic
# differently in an in-process compile, a cache load and the parallel batch, and the fit
# amplifies those last-bit differences into different printed numbers. Strict IEEE
# arithmetic gives the same bits cold or warm and on any number of threads.


@njit(cache=True, inline="always")
def _deriv(p, c, s, u, v, r, F, tau, cn, ce, imu, imv, imr):
    """Eqs. (1)-(6) with c = cos(psi), s = sin(psi) and imu = 1/m_u etc.; a constant current
    adds to (1)-(2)."""
    d_u = -p[_XU] - p[_XUU] * abs(u)  # D_u
    d_v = -p[_YV] - p[_YVV] * abs(v)  # D_v
    d_r = -p[_NR] - p[_NRR] * abs(r)  # D_r
    dx = u * c - v * s + cn  # (1)
    dy = u * s + v * c + ce  # (2)
    du = (F + p[_MV] * v * r - d_u * u) * imu  # (4)
    dv = (-p[_MU] * u * r - d_v * v) * imv  # (5)
    dr = (tau + (p[_MU] - p[_MV]) * u * v - d_r * r) * imr  # (6)
    return dx, dy, r, du, dv, dr  # (3): psi' = r


@njit(cache=True, inline="always")
def _rotate(c, s, d):
    """cos and sin of (psi + d) from c = cos(psi), s = sin(psi).

    RK4's stage increments d are small, so their sine and cosine come from Taylor series
    accurate to ~1e-15 for |d| < 0.25 rad; this halves the cost of a step. Larger d uses libm.
    """
    if abs(d) < 0.25:
        d2 = d * d
        sd = d * (1.0 - d2 * (1.0 / 6.0) * (1.0 - d2 * (1.0 / 20.0) * (1.0 - d2 * (1.0 / 42.0) * (
            1.0 - d2 * (1.0 / 72.0) * (1.0 - d2 * (1.0 / 110.0))))))
        cd = 1.0 - d2 * 0.5 * (1.0 - d2 * (1.0 / 12.0) * (1.0 - d2 * (1.0 / 30.0) * (
            1.0 - d2 * (1.0 / 56.0) * (1.0 - d2 * (1.0 / 90.0)))))
    else:
        sd = math.sin(d)
        cd = math.cos(d)
    return c * cd - s * sd, s * cd + c * sd


def _rk4_step(p, st, c0, s0, h, F, tau, cn, ce, out):
    """One RK4 step of length h from state st, whose heading has cosine c0 and sine s0."""
    u, v, r = st[3], st[4], st[5]
    hh = 0.5 * h
    imu = 1.0 / p[_MU]
    imv = 1.0 / p[_MV]
    imr = 1.0 / p[_MR]
    k1 = _deriv(p, c0, s0, u, v, r, F, tau, cn, ce, imu, imv, imr)
    c1, s1 = _rotate(c0, s0, hh * k1[2])
    k2 = _deriv(p, c1, s1, u + hh * k1[3], v + hh * k1[4], r + hh * k1[5], F, tau, cn, ce, imu, imv, imr)
    c2, s2 = _rotate(c0, s0, hh * k2[2])
    k3 = _deriv(p, c2, s2, u + hh * k2[3], v + hh * k2[4], r + hh * k2[5], F, tau, cn, ce, imu, imv, imr)
    c3, s3 = _rotate(c0, s0, h * k3[2])
    k4 = _deriv(p, c3, s3, u + h * k3[3], v + h * k3[4], r + h * k3[5], F, tau, cn, ce, imu, imv, imr)
    h6 = h * (1.0 / 6.0)
    out[0] = st[0] + h6 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
    out[1] = st[1] + h6 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
    out[2] = st[2] + h6 * (k1[2] + 2.0 * k2[2] + 2.0 * k3[2] + k4[2])
    out[3] = st[3] + h6 * (k1[3] + 2.0 * k2[3] + 2.0 * k3[3] + k4[3])
    out[4] = st[4] + h6 * (k1[4] + 2.0 * k2[4] + 2.0 * k3[4] + k4[4])
    out[5] = st[5] + h6 * (k1[5] + 2.0 * k2[5] + 2.0 * k3[5] + k4[5])


# The step on the integrator's main path is inlined into run_one at numba's IR level (a
# quarter of a batch's time); the two steps of event location are plain calls. Inlining
# every helper at every call site doubled the first run's compile (17.8 s against 10.8 s
# here) for no speed; LLVM's own inliner takes the small helpers. Inlining moves no
# arithmetic, so the results are the same bits.
_rk4 = njit(cache=True)(_rk4_step)
_rk4_hot = njit(inline="always")(_rk4_step)


@njit(cache=True)
def _switch_fn(code, lp, cl, sl, st, c, s):
    """sin(psi - sigma) for law (22); sin(psi + dpsi - psi_r(x, y)) for law (23)-(24).

    c, s are cos and sin of psi; cl, sl those of lp[2] (sigma or dpsi). With
    psi_r = atan2(dy, dx), sin(psi + dpsi - psi_r) = (sin(psi + dpsi) dx - cos(psi + dpsi) dy) / d.
    """
    if code == LAW_DIRECTION:
        return s * cl - c * sl
    sp = s * cl + c * sl
    cp = c * cl - s * sl
    dx = lp[3] - st[0]
    dy = lp[4] - st[1]
    d2 = dx * dx + dy * dy
    if d2 == 0.0:
        return sp
    return (sp * dx - cp * dy) / math.sqrt(d2)


@njit(cache=True)
def _switch_at(code, lp, cl, sl, st):
    return _switch_fn(code, lp, cl, sl, st, math.cos(st[2]), math.sin(st[2]))


@njit(cache=True)
def _clip(a):
    if a > 100.0:
        return 100.0
    if a < -100.0:
        return -100.0
    return a


@njit(cache=True)
def _wrap(a):
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@njit(cache=True)
def _record(ev, k, t, s, mode):
    """Store switch event k (time, position, heading, new level); False when the buffer is full."""
    if k >= ev.shape[0]:
        return False
    ev[k, 0] = t
    ev[k, 1] = s[0]
    ev[k, 2] = s[1]
    ev[k, 3] = s[2]
    ev[k, 4] = mode
    return True


@njit(cache=True)
def run_one(p, s0, t0, n_out, out_dt, dt, ctrl_dt, cn, ce,
            pre_code, pre_lp, fault_t, post_code, post_lp,
            cmd_t, cmd_ap, cmd_as, zeno_dwell, lag, out, ev, sl):
    """Integrate one scenario. ctrl_dt <= 0 selects the continuous switching law.

    lag > 0 (discrete controllers only): the thrusters act on a command `lag` seconds after
    the controller gives it (a dead time: the drive's latency and spin-up, unmodelled by the
    controller); the output's a_p, a_s are the commands as given, as a log records them.

    Fills out[n_out, 9] (sampled exactly at t0 + k*out_dt), ev[:, 5] (switch events) and
    sl[:, 2] (sliding intervals). Returns (switches, sliding intervals, status).

    One function on purpose, the project's one over 80 lines: the integrator's loop with the
    switching law, the event location and the output sampling inline, so that numba keeps the
    state in registers; split into calls, each RK4 step would pass the state arrays between
    them in the hot loop (this kernel was not split, so no timing of a split one exists).
    """
    s = s0.copy()
    tmp = np.empty(6)
    cl = math.cos(pre_lp[2])
    sl_ = math.sin(pre_lp[2])
    tmp2 = np.empty(6)
    t = t0
    continuous = ctrl_dt <= 0.0
    phase = 0
    code = pre_code
    lp = pre_lp
    if fault_t <= t0 + _EPS_T:
        phase = 1
        code = post_code
        lp = post_lp
        cl = math.cos(lp[2])
        sl_ = math.sin(lp[2])
    starboard_dead = phase == 1 and fault_t > -1e300
    mode = 1.0
    has_mode = False
    need_eval = True
    ap = 0.0
    as_ = 0.0
    k_out = 0
    k_tick = 0
    cmd_idx = 0
    n_cmd = cmd_t.shape[0]
    n_ev = 0
    n_sl = 0
    max_sl = sl.shape[0]
    status = STATUS_OK
    sliding = False
    quiet = 0
    quick = 0
    last_sw = -1e300
    delayed = lag > 0.0
    # the commands given but not yet acting (time they act, a_p, a_s), oldest first
    q_t = np.empty(64)
    q_ap = np.empty(64)
    q_as = np.empty(64)
    q_head = 0
    q_n = 0
    act_p = 0.0
    act_s = 0.0
    given_p = np.nan
    given_s = np.nan
    while True:
        if not (math.isfinite(t) and math.isfinite(s[0] + s[1] + s[2] + s[3] + s[4] + s[5])):
            # Diverged: the rest of the run is not a number, and the loop ends here (a time of
            # NaN never reaches its next sample: a fitted model with a yaw time constant of
            # 0.05 s, under the continuous law, looped for ever).
            for k in range(k_out, n_out):
                out[k, 0] = t0 + k * out_dt
                for i in range(1, out.shape[1]):
                    out[k, i] = np.nan
            status = STATUS_DIVERGED
            break
        # Fault: from here on the starboard thruster is dead and the emergency law drives a_p.
        if phase == 0 and t >= fault_t - _EPS_T:
            phase = 1
            code = post_code
            lp = post_lp
            starboard_dead = True
            need_eval = True
            has_mode = False
            cl = math.cos(lp[2])
            sl_ = math.sin(lp[2])
        if code == LAW_COMMANDS:
            while cmd_idx + 1 < n_cmd and cmd_t[cmd_idx + 1] <= t + _EPS_T:
                cmd_idx += 1
        c0 = math.cos(s[2])
        s0_ = math.sin(s[2])
        tick = False
        if not continuous:
            while t0 + k_tick * ctrl_dt <= t + _EPS_T:
                k_tick += 1
                tick = True
        if need_eval or tick or continuous or code == LAW_COMMANDS:
            if code == LAW_DIRECTION or code == LAW_HOMING:
                if need_eval or tick or sliding or not has_mode:
                    new_mode = 1.0 if _switch_fn(code, lp, cl, sl_, s, c0, s0_) >= 0.0 else -1.0
                    if has_mode and new_mode != mode:
                        if not _record(ev, n_ev, t, s, new_mode):
                            status = STATUS_EVENTS_TRUNCATED
                        n_ev += 1
                    mode = new_mode
                    has_mode = True
                ap = lp[0] + lp[1] * mode
                as_ = 0.0
            elif code == LAW_CONSTANT:
                ap = lp[0]
                as_ = lp[1]
                has_mode = False
            elif code == LAW_COMMANDS:
                ap = cmd_ap[cmd_idx]
                as_ = cmd_as[cmd_idx]
                has_mode = False
            else:  # LAW_NOMINAL
                if lp[1] == 0.0:
                    ref = lp[2]
                else:
                    ref = math.atan2(lp[3] - s[1], lp[2] - s[0])
                d = lp[4] * _wrap(ref - s[2]) - lp[5] * s[5]
                ap = lp[0] + d
                as_ = lp[0] - d
                has_mode = False
            ap = _clip(ap)
            as_ = _clip(as_)
            if starboard_dead:
                as_ = 0.0
            need_eval = False
            if delayed and (ap != given_p or as_ != given_s):
                if q_n < 64:
                    k = (q_head + q_n) % 64
                    q_t[k] = t + lag
                    q_ap[k] = ap
                    q_as[k] = as_
                    q_n += 1
                given_p = ap
                given_s = as_
        if delayed:
            while q_n > 0 and q_t[q_head] <= t + _EPS_T:
                act_p = q_ap[q_head]
                act_s = q_as[q_head]
                q_head = (q_head + 1) % 64
                q_n -= 1
        # Output, sampled exactly on its grid.
        if t >= t0 + k_out * out_dt - _EPS_T:
            out[k_out, 0] = t0 + k_out * out_dt
            for i in range(6):
                out[k_out, 1 + i] = s[i]
            out[k_out, 7] = ap
            out[k_out, 8] = as_
            k_out += 1
            if k_out >= n_out:
                break
        # Next instant at which something must happen: a sample, a tick, the fault, a command.
        nb = t0 + k_out * out_dt
        if not continuous:
            nb = min(nb, t0 + k_tick * ctrl_dt)
        if phase == 0:
            nb = min(nb, fault_t)
        if code == LAW_COMMANDS:
            if t < cmd_t[0] - _EPS_T:
                nb = min(nb, cmd_t[0])
            elif cmd_idx + 1 < n_cmd:
                nb = min(nb, cmd_t[cmd_idx + 1])
        if delayed and q_n > 0:
            nb = min(nb, q_t[q_head])
        h = min(dt, nb - t)
        if delayed:
            fp = p[_K] * abs(act_p) * act_p
            fs = p[_K] * abs(act_s) * act_s
        else:
            fp = p[_K] * abs(ap) * ap
            fs = p[_K] * abs(as_) * as_
        F = fp + fs
        tau = p[_L] * (fp - fs)
        _rk4_hot(p, s, c0, s0_, h, F, tau, cn, ce, tmp)
        if continuous and has_mode:
            g1 = _switch_at(code, lp, cl, sl_, tmp)
            crossed = (g1 >= 0.0) != (mode > 0.0)
            if sliding:
                # Sliding (Zeno) regime: chatter at step resolution; leave it once the
                # surface stops attracting for three consecutive steps.
                if crossed:
                    quiet = 0
                else:
                    quiet += 1
                    if quiet >= 3:
                        sliding = False
                        quick = 0
                        if n_sl <= max_sl and n_sl > 0:
                            sl[n_sl - 1, 1] = t + h
            elif crossed:
                # Locate the switching instant inside the step (Illinois regula falsi).
                a = 0.0
                ga = _switch_fn(code, lp, cl, sl_, s, c0, s0_)
                b = h
                gb = g1
                side = 0
                for _ in range(80):
                    if b - a <= 1e-12:
                        break
                    denom = gb - ga
                    c = 0.5 * (a + b)
                    if denom != 0.0:
                        c = (a * gb - b * ga) / denom
                        if c <= a or c >= b:
                            c = 0.5 * (a + b)
                    _rk4(p, s, c0, s0_, c, F, tau, cn, ce, tmp2)
                    gc = _switch_at(code, lp, cl, sl_, tmp2)
                    if (gc >= 0.0) == (gb >= 0.0):
                        b = c
                        gb = gc
                        if side == -1:
                            ga *= 0.5
                        side = -1
                    else:
                        a = c
                        ga = gc
                        if side == 1:
                            gb *= 0.5
                        side = 1
                    if abs(gc) < 1e-15:
                        b = c
                        break
                _rk4(p, s, c0, s0_, b, F, tau, cn, ce, tmp)
                for i in range(6):
                    s[i] = tmp[i]
                t += b
                mode = -mode
                if not _record(ev, n_ev, t, s, mode):
                    status = STATUS_EVENTS_TRUNCATED
                n_ev += 1
                if t - last_sw < zeno_dwell:
                    quick += 1
                else:
                    quick = 0
                last_sw = t
                if quick >= 3:
                    sliding = True
                    quiet = 0
                    if n_sl < max_sl:
                        sl[n_sl, 0] = t
                        sl[n_sl, 1] = np.inf
                    n_sl += 1
                if abs(t - nb) < _EPS_T:
                    t = nb
                continue
        for i in range(6):
            s[i] = tmp[i]
        t += h
        if abs(t - nb) < _EPS_T:
            t = nb
    if sliding and 0 < n_sl <= max_sl:
        sl[n_sl - 1, 1] = t
    return n_ev, n_sl, status


@njit(cache=True, parallel=True)
def run_batch(P, S0, T0, n_out, out_dt, dt, ctrl_dt, CUR,
              PRE_CODE, PRE_LP, FAULT, POST_CODE, POST_LP,
              cmd_t, cmd_ap, cmd_as, CMD, zeno_dwell, LAG, OUT, EV, SL, COUNTS):
    """run_one over N scenarios in parallel; scenario i replays cmd[CMD[i, 0]:CMD[i, 1]]
    (scenarios may share a range)."""
    n = P.shape[0]
    for i in prange(n):
        a = CMD[i, 0]
        b = CMD[i, 1]
        res = run_one(P[i], S0[i], T0[i], n_out, out_dt, dt, ctrl_dt, CUR[i, 0], CUR[i, 1],
                      PRE_CODE[i], PRE_LP[i], FAULT[i], POST_CODE[i], POST_LP[i],
                      cmd_t[a:b], cmd_ap[a:b], cmd_as[a:b], zeno_dwell, LAG[i], OUT[i], EV[i], SL[i])
        COUNTS[i, 0] = res[0]
        COUNTS[i, 1] = res[1]
        COUNTS[i, 2] = res[2]
