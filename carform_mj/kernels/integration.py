"""RK4 of the closed loop (the kinematic backend) and of the ideal open loop.

:func:`rk4_segment` integrates eq. (2) with the law of :func:`carform_mj.kernels.law` at every
stage (:func:`closed_loop_rates`) and the anti-windup state of eq. (19); :func:`rk4_channel_segment`
does so through a network channel, exchanging at its period without leaving compiled code.
:func:`open_loop_segment` integrates eq. (2) under input tables (:mod:`carform_mj.openloop`). Each
has a ``_parallel`` form on numba's thread pool, bitwise the serial one.

**Why each integrator writes its RK4 out.** Four kernels step RK4: the closed loop
(:func:`rk4_entry`) and the open loop (:func:`open_loop_entry`), both eq. (2) on ``(N, 4)``; the
actuated backend's rolling body (:func:`carform_mj.kernels.actuated_step`, also
:func:`carform_mj.identify.replay`'s step) and its dynamic body
(:func:`carform_mj.kernels.dynamic_step`). Where two copies integrated one ODE they are one step
now (the rolling body's: the backend's and the identification's); the four stay four because one
generic step is slower: a step that takes the rate function as an argument makes every caller
uncacheable (numba: "uses dynamic globals") and slower, and a shared helper for the stages'
arithmetic alone (``out = x + c·k``, the weighted update), inlined, slows the rolling body, whose
rates are cheap, by its loop over ``x.shape[1]`` where each integrator's runs to a constant
column count, 4 or ``ACT_STATE`` (measured: docs/notes/2026-12-24-house-speed.md). The stages
also differ in more than the rate function: the closed loop's stage times and recorded inputs,
the dynamic body's tyre and contact forces held over the step. The numpy references keep their
own RK4 on purpose, as the independent check (:func:`carform_mj.mujoco_car.reference_rollout`,
:func:`carform_mj.dynamics.step`).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from .bundles import Segment, Stages, Trajectory
from .cache import CACHE
from .control import law, steer_side
from .geometry import alpha_point
from .layout import (
    FB_INTERNAL,
    P_E,
    P_KS,
    P_L3,
    P_STEER_LIMIT,
    S_AX,
    S_AY,
    S_CB,
    S_CT,
    S_SAT,
    S_SB,
    S_SPD,
    S_ST,
    S_TX,
    S_TY,
    SCRATCH,
)
from .network import channel_exchange, noisy_measurement


@numba.njit(cache=CACHE, inline="always")
def rk4_work(n, m):
    """Fresh RK4 work arrays (:class:`~carform_mj.kernels.Stages`) for an ``(n, m)`` state."""
    return Stages(np.empty((n, m)), np.empty((n, m)), np.empty((n, m)), np.empty((n, m)), np.empty((n, m)))


@numba.njit(cache=CACHE)
def closed_loop_rates(b, state, laws, extensions, net, traj, traj_entry, traj_step, scratch, rate, vu):
    """Closed-loop rates ``rate`` ``(N, 4)`` and inputs ``vu`` of batch entry ``b`` at one RK stage.

    ``state`` ``(N, 4)`` is (x, y, θ, β_state); ``laws``, ``extensions``, ``net``, ``traj``,
    ``traj_entry``, ``traj_step``: the law's (:func:`law`), with the channel's own-pose errors
    ``net.noise``;
    ``scratch`` ``(N, SCRATCH)`` its work array. Four trigonometric calls per robot (cos/sin of θ
    and of the fed-back β; θ+β by the addition formulas) keep this at tens of nanoseconds.
    """
    p, feedback = laws.params, laws.feedback
    if net is not None:  # pruned with net None: the plain law
        noise = net.noise
    n = state.shape[0]
    # Every robot's own α: what it broadcasts to its neighbours.
    for i in range(n):
        l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
        beta_fb = state[i, 3] if feedback == FB_INTERNAL else min(max(state[i, 3], -lim), lim)
        ct, st = math.cos(state[i, 2]), math.sin(state[i, 2])
        cb, sb = math.cos(beta_fb), math.sin(beta_fb)
        scratch[i, S_AX], scratch[i, S_AY] = alpha_point(state[i, 0], state[i, 1], ct, st, cb, sb, l3, e)
        scratch[i, S_CB] = cb
        scratch[i, S_SB] = sb
        scratch[i, S_CT] = ct
        scratch[i, S_ST] = st
        if extensions is not None:
            scratch[i, S_SAT] = steer_side(state[i, 3], lim)
            scratch[i, S_SPD] = math.nan
        if net is not None or extensions is not None:  # the true α, which the others sense
            scratch[i, S_TX] = scratch[i, S_AX]
            scratch[i, S_TY] = scratch[i, S_AY]
        if net is not None:  # its own measurement (measure_noisy), with the errors drawn at the exchange
            rate[i, 0], rate[i, 1] = ct, st  # the true heading's, kept for the motion below
            ax, ay = scratch[i, S_TX], scratch[i, S_TY]
            if net.use_own:
                ax, ay = net.own[b, i, 0], net.own[b, i, 1]
            nt = noise[b, i, 2]
            if noise.shape[2] == 5:  # cos, sin of the heading error, computed at the exchange
                c, s = noise[b, i, 3], noise[b, i, 4]
            else:
                c, s = math.cos(nt), math.sin(nt)
            x, y, nx, ny = state[i, 0], state[i, 1], noise[b, i, 0], noise[b, i, 1]
            measured = noisy_measurement(x, y, state[i, 2], ct, st, ax, ay, nx, ny, nt, c, s)
            scratch[i, S_AX], scratch[i, S_AY], scratch[i, S_CT], scratch[i, S_ST] = measured
    law(b, laws, extensions, net, traj, traj_entry, traj_step, scratch, vu)
    # The car moves with the physical angle sat(β_state): eq. (2), and the anti-windup (19).
    for i in range(n):
        l3, lim, ks = p[P_L3, b, i], p[P_STEER_LIMIT, b, i], p[P_KS, b, i]
        cb, sb, ct, st = scratch[i, S_CB], scratch[i, S_SB], scratch[i, S_CT], scratch[i, S_ST]
        if net is not None:  # the law saw the measured heading; the car turns with its true one
            ct, st = rate[i, 0], rate[i, 1]
        beta_state = state[i, 3]
        beta = min(max(beta_state, -lim), lim)
        if feedback == FB_INTERNAL:
            cb, sb = math.cos(beta), math.sin(beta)
        v = vu[i, 0]
        speed = l3 * cb * v
        rate[i, 0] = speed * ct
        rate[i, 1] = speed * st
        rate[i, 2] = sb * v
        rate[i, 3] = vu[i, 1] - ks * (beta_state - beta)


@numba.njit(cache=CACHE)
def rk4_entry(b, state, seg, laws, extensions, net, traj, out_state, out_vu):
    """Advance batch entry ``b`` of ``state`` ``(B, N, 4)`` ``seg.nsteps`` RK4 steps of ``seg.h`` in
    place from the global step ``seg.step0`` (:class:`~carform_mj.kernels.Segment`), recording every
    ``seg.every`` steps.

    ``traj`` (:class:`~carform_mj.kernels.Trajectory`) holds m and ṁ at the half-step grid of this
    segment, ``(Bm, 2·nsteps+1, 2)`` with ``Bm`` 1 (shared trajectory) or B; ``laws``, ``extensions``,
    ``net``: the law's (:func:`law`). A step with global index s is recorded (state and the inputs
    of its first stage) at row ``s // every`` of ``out_state`` ``(B, R, N, 4)`` and ``out_vu``
    ``(B, R, N, 2)`` when ``s % every == 0``; ``nsteps = 0`` only records the current state. Each
    entry has its own scratch, so entries may run in parallel.
    """
    step0, nsteps, h, every = seg.step0, seg.nsteps, seg.h, seg.every
    n = state.shape[1]
    st = rk4_work(n, 4)
    k1, k2, k3, k4, tmp = st.k1, st.k2, st.k3, st.k4, st.tmp
    vu = np.empty((n, 2))
    vu_tmp = np.empty((n, 2))
    scratch = np.empty((n, SCRATCH))
    traj_entry = b if traj.m.shape[0] > 1 else 0
    x = state[b]
    for s in range(max(nsteps, 1)):
        g = step0 + s
        closed_loop_rates(b, x, laws, extensions, net, traj, traj_entry, 2 * s, scratch, k1, vu)
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        closed_loop_rates(b, tmp, laws, extensions, net, traj, traj_entry, 2 * s + 1, scratch, k2, vu_tmp)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        closed_loop_rates(b, tmp, laws, extensions, net, traj, traj_entry, 2 * s + 1, scratch, k3, vu_tmp)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        closed_loop_rates(b, tmp, laws, extensions, net, traj, traj_entry, 2 * s + 2, scratch, k4, vu_tmp)
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=CACHE)
def alphas_now(state, p, feedback, out):
    """Every robot's α ``(B, N, 2)`` at ``state`` ``(B, N, 4)``, as :func:`closed_loop_rates` computes it for
    the law (the physical β ``sat(β_state)``, or the state itself with the feedback ``FB_INTERNAL``)."""
    for b in range(state.shape[0]):
        for i in range(state.shape[1]):
            l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
            beta = state[b, i, 3] if feedback == FB_INTERNAL else min(max(state[b, i, 3], -lim), lim)
            ct, st = math.cos(state[b, i, 2]), math.sin(state[b, i, 2])
            cb, sb = math.cos(beta), math.sin(beta)
            out[b, i, 0], out[b, i, 1] = alpha_point(state[b, i, 0], state[b, i, 1], ct, st, cb, sb, l3, e)


@numba.njit(cache=CACHE)
def rk4_segment(state, seg, laws, extensions, net, traj, out_state, out_vu):
    """:func:`rk4_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_entry(b, state, seg, laws, extensions, net, traj, out_state, out_vu)


@numba.njit(cache=CACHE, parallel=True)
def rk4_segment_parallel(state, seg, laws, extensions, net, traj, out_state, out_vu):
    """:func:`rk4_entry` for every batch entry on numba's thread pool. The entries share nothing
    but read-only inputs, so the result is bitwise that of :func:`rk4_segment` at any thread count."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)  # prange's index is unsigned; mixed with int64 it would widen to float
        rk4_entry(b, state, seg, laws, extensions, net, traj, out_state, out_vu)


@numba.njit(cache=CACHE)
def rk4_channel_entry(
    b, state, seg, per_exchange, laws, extensions, net, chan, traj, alpha, out_state, out_vu
):
    """:func:`rk4_entry` through a network channel (``net``, ``chan``: its
    :class:`~carform_mj.kernels.NetView` and :class:`~carform_mj.kernels.ChannelState`): at every
    step ``g`` that is a multiple of ``per_exchange`` (the channel's period in steps) entry ``b``
    first sends every robot's α at its state (:func:`alphas_now`, into ``alpha`` ``(B, N, 2)``) over
    :func:`channel_exchange` (exchange ``g // per_exchange`` at ``g·h``), then integrates on to the
    next one. Bit for bit the loop that stopped the compiled segment at every exchange to run the
    channel in numpy, without leaving it."""
    h, every = seg.h, seg.every
    g, end = seg.step0, seg.step0 + seg.nsteps
    while True:
        if g % per_exchange == 0:
            alphas_now(state[b : b + 1], laws.params[:, b : b + 1], laws.feedback, alpha[b : b + 1])
            channel_exchange(b, g // per_exchange, g * h, alpha[b], net, chan)
        ns = min(end - g, per_exchange - g % per_exchange)
        first = 2 * (g - seg.step0)
        part = Trajectory(traj.m[:, first:], traj.m_dot[:, first:])
        rk4_entry(b, state, Segment(g, ns, h, every), laws, extensions, net, part, out_state, out_vu)
        g += ns
        if g >= end:
            break


@numba.njit(cache=CACHE)
def rk4_channel_segment(
    state, seg, per_exchange, laws, extensions, net, chan, traj, alpha, out_state, out_vu
):
    """:func:`rk4_channel_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_channel_entry(
            b, state, seg, per_exchange, laws, extensions, net, chan, traj, alpha, out_state, out_vu
        )


@numba.njit(cache=CACHE, parallel=True)
def rk4_channel_segment_parallel(state, seg, per_exchange, laws, extensions, net, chan, traj, alpha,
                                 out_state, out_vu):  # fmt: skip
    """:func:`rk4_channel_entry` for every batch entry on numba's thread pool: each entry draws from
    its own generator and writes its own rows, so the result is bitwise the serial one."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        rk4_channel_entry(
            b, state, seg, per_exchange, laws, extensions, net, chan, traj, alpha, out_state, out_vu
        )


@numba.njit(cache=CACHE)
def open_loop_rates(x, vu, l3, out):
    """Rates ``out`` ``(N, 4)`` of eq. (2) with β̇ = u at the state ``x`` ``(N, 4)`` (x, y, θ, β) and
    inputs ``vu`` ``(N, 2)`` (v [1/s], u [rad/s]): :func:`carform_mj.carmodel.pose_rate`, compiled."""
    for i in range(x.shape[0]):
        v = vu[i, 0]
        speed = l3[i] * math.cos(x[i, 3]) * v
        out[i, 0] = speed * math.cos(x[i, 2])
        out[i, 1] = speed * math.sin(x[i, 2])
        out[i, 2] = math.sin(x[i, 3]) * v
        out[i, 3] = vu[i, 1]


@numba.njit(cache=CACHE)
def open_loop_entry(b, state, seg, inputs, out_state, out_vu):
    """Advance batch entry ``b`` of the ideal open loop ``seg.nsteps`` RK4 steps of ``seg.h`` in
    place (eq. 2), from the global step ``seg.step0`` (:class:`~carform_mj.kernels.Segment`).

    Row ``r`` of the entry's input table ``inputs`` (:class:`~carform_mj.kernels.InputTable`) holds
    from global step ``starts[b, r]`` on: v = ``v[b, r]`` [1/s] and the steering target
    ``beta[b, r]`` [rad]. Over each step the steering rate is held at
    ``u = clip((target − β)/h, ±u_max)`` (``inf``: the target is reached in one step),
    :func:`carform_mj.carmodel.open_loop_steer_rate`. Recorded like :func:`rk4_entry`: at step s
    with ``s % every == 0``, the state and that step's inputs.
    """
    step0, nsteps, h, every = seg.step0, seg.nsteps, seg.h, seg.every
    starts, v_tab, beta_tab, l3, u_max = inputs.starts, inputs.v, inputs.beta, inputs.l3, inputs.u_max
    n = state.shape[1]
    st = rk4_work(n, 4)
    k1, k2, k3, k4, tmp = st.k1, st.k2, st.k3, st.k4, st.tmp
    vu = np.empty((n, 2))
    x = state[b]
    r = 0
    for s in range(max(nsteps, 1)):
        g = step0 + s
        while r + 1 < starts.shape[1] and starts[b, r + 1] <= g:
            r += 1
        for i in range(n):
            vu[i, 0] = v_tab[b, r, i]
            vu[i, 1] = min(max((beta_tab[b, r, i] - x[i, 3]) / h, -u_max[b, i]), u_max[b, i])
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        open_loop_rates(x, vu, l3[b], k1)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        open_loop_rates(tmp, vu, l3[b], k2)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        open_loop_rates(tmp, vu, l3[b], k3)
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        open_loop_rates(tmp, vu, l3[b], k4)
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=CACHE)
def open_loop_segment(state, seg, inputs, out_state, out_vu):
    """:func:`open_loop_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        open_loop_entry(b, state, seg, inputs, out_state, out_vu)


@numba.njit(cache=CACHE, parallel=True)
def open_loop_segment_parallel(state, seg, inputs, out_state, out_vu):
    """:func:`open_loop_entry` for every batch entry on numba's thread pool (bitwise the serial one)."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        open_loop_entry(b, state, seg, inputs, out_state, out_vu)
