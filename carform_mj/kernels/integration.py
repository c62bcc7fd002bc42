"""RK4 of the closed loop (the kinematic backend) and of the ideal open loop.

:func:`rk4_segment` integrates eq. (2) with the law of :func:`carform_mj.kernels.law` at every
stage (:func:`closed_loop_rates`) and the anti-windup state of eq. (19); :func:`rk4_channel_segment`
does so through a network channel, exchanging at its period without leaving compiled code.
:func:`open_loop_segment` integrates eq. (2) under input tables (:mod:`carform_mj.openloop`). Each
has a ``_parallel`` form on numba's thread pool, bitwise the serial one.
"""

from __future__ import annotations

import math

import numba
import numpy as np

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


@numba.njit(cache=CACHE)
def closed_loop_rates(state, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, internal,
                      ff_paper, net, ext, noise, scratch, rate, vu):  # fmt: skip
    """Closed-loop rates ``rate`` ``(N, 4)`` and inputs ``vu`` of batch entry ``b`` at one RK stage.

    ``state`` ``(N, 4)`` is (x, y, θ, β_state). Four trigonometric calls per robot (cos/sin of θ
    and of the fed-back β; θ+β by the addition formulas) keep this at tens of nanoseconds.
    """
    n = state.shape[0]
    # Every robot's own α: what it broadcasts to its neighbours.
    for i in range(n):
        l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
        beta_fb = state[i, 3] if internal == FB_INTERNAL else min(max(state[i, 3], -lim), lim)
        ct, st = math.cos(state[i, 2]), math.sin(state[i, 2])
        cb, sb = math.cos(beta_fb), math.sin(beta_fb)
        scratch[i, S_AX], scratch[i, S_AY] = alpha_point(state[i, 0], state[i, 1], ct, st, cb, sb, l3, e)
        scratch[i, S_CB] = cb
        scratch[i, S_SB] = sb
        scratch[i, S_CT] = ct
        scratch[i, S_ST] = st
        if ext is not None:
            scratch[i, S_SAT] = steer_side(state[i, 3], lim)
            scratch[i, S_SPD] = math.nan
        if net is not None or ext is not None:  # the true α, which the others sense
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
    law(scratch, m_tab, md_tab, bm, tm, p, b, indptr, nbr, off, marching, leader, ff_paper, net, ext, vu)
    # The car moves with the physical angle sat(β_state): eq. (2), and the anti-windup (19).
    for i in range(n):
        l3, lim, ks = p[P_L3, b, i], p[P_STEER_LIMIT, b, i], p[P_KS, b, i]
        cb, sb, ct, st = scratch[i, S_CB], scratch[i, S_SB], scratch[i, S_CT], scratch[i, S_ST]
        if net is not None:  # the law saw the measured heading; the car turns with its true one
            ct, st = rate[i, 0], rate[i, 1]
        beta_state = state[i, 3]
        beta = min(max(beta_state, -lim), lim)
        if internal == FB_INTERNAL:
            cb, sb = math.cos(beta), math.sin(beta)
        v = vu[i, 0]
        speed = l3 * cb * v
        rate[i, 0] = speed * ct
        rate[i, 1] = speed * st
        rate[i, 2] = sb * v
        rate[i, 3] = vu[i, 1] - ks * (beta_state - beta)


@numba.njit(cache=CACHE)
def rk4_entry(
    b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
    marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu,
):  # fmt: skip
    """Advance batch entry ``b`` ``nsteps`` RK4 steps in place, recording every ``every`` steps.

    ``m_tab``/``md_tab`` hold m and ṁ at the half-step grid of this segment, ``(Bm, 2·nsteps+1, 2)``
    with ``Bm`` 1 (shared trajectory) or B. A step with global index s is recorded (state and the
    inputs of its first stage) at row ``s // every`` when ``s % every == 0``; ``nsteps = 0`` only
    records the current state. Each entry has its own scratch, so entries may run in parallel.
    """
    n = state.shape[1]
    k1 = np.empty((n, 4))
    k2 = np.empty((n, 4))
    k3 = np.empty((n, 4))
    k4 = np.empty((n, 4))
    tmp = np.empty((n, 4))
    vu = np.empty((n, 2))
    vu_tmp = np.empty((n, 2))
    scratch = np.empty((n, SCRATCH))
    bm = b if m_tab.shape[0] > 1 else 0
    x = state[b]
    for s in range(max(nsteps, 1)):
        g = step0 + s
        closed_loop_rates(x, m_tab, md_tab, bm, 2 * s, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k1, vu)  # fmt: skip
        if g % every == 0:
            out_state[b, g // every] = x
            out_vu[b, g // every] = vu
        if nsteps == 0:
            break
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k1[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k2, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + 0.5 * h * k2[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 1, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k3, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                tmp[i, d] = x[i, d] + h * k3[i, d]
        closed_loop_rates(tmp, m_tab, md_tab, bm, 2 * s + 2, p, b, indptr, nbr, off,
               marching, leader, internal, ff_paper, net, ext, noise, scratch, k4, vu_tmp)  # fmt: skip
        for i in range(n):
            for d in range(4):
                x[i, d] += h / 6.0 * (k1[i, d] + 2.0 * k2[i, d] + 2.0 * k3[i, d] + k4[i, d])


@numba.njit(cache=CACHE)
def alphas_now(state, p, internal, out):
    """Every robot's α ``(B, N, 2)`` at ``state`` ``(B, N, 4)``, as :func:`closed_loop_rates` computes it for
    the law (the physical β ``sat(β_state)``, or the state itself with ``internal``)."""
    for b in range(state.shape[0]):
        for i in range(state.shape[1]):
            l3, e, lim = p[P_L3, b, i], p[P_E, b, i], p[P_STEER_LIMIT, b, i]
            beta = state[b, i, 3] if internal == FB_INTERNAL else min(max(state[b, i, 3], -lim), lim)
            ct, st = math.cos(state[b, i, 2]), math.sin(state[b, i, 2])
            cb, sb = math.cos(beta), math.sin(beta)
            out[b, i, 0], out[b, i, 1] = alpha_point(state[b, i, 0], state[b, i, 1], ct, st, cb, sb, l3, e)


@numba.njit(cache=CACHE)
def rk4_segment(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                 marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu):  # fmt: skip
    """:func:`rk4_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip


@numba.njit(cache=CACHE, parallel=True)
def rk4_segment_parallel(state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, out_state,
                          out_vu):  # fmt: skip
    """:func:`rk4_entry` for every batch entry on numba's thread pool. The entries share nothing
    but read-only inputs, so the result is bitwise that of :func:`rk4_segment` at any thread count."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)  # prange's index is unsigned; mixed with int64 it would widen to float
        rk4_entry(b, state, step0, nsteps, h, every, m_tab, md_tab, p, indptr, nbr, off,
                   marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip


@numba.njit(cache=CACHE)
def rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                      marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                      out_vu):  # fmt: skip
    """:func:`rk4_entry` through a network channel: at every step ``g`` that is a multiple of
    ``per_exchange`` (the channel's period in steps) entry ``b`` first sends every robot's α at its
    state (:func:`alphas_now`, into ``alpha`` ``(B, N, 2)``) over :func:`channel_exchange` (exchange
    ``g // per_exchange`` at ``g·h``), then integrates on to the next one. Bit for bit the loop that
    stopped the compiled segment at every exchange to run the channel in numpy, without leaving it."""
    g, end = step0, step0 + nsteps
    while True:
        if g % per_exchange == 0:
            alphas_now(state[b : b + 1], p[:, b : b + 1], internal, alpha[b : b + 1])
            channel_exchange(b, g // per_exchange, g * h, alpha[b], net, noise, chan)
        ns = min(end - g, per_exchange - g % per_exchange)
        first = 2 * (g - step0)
        rk4_entry(b, state, g, ns, h, every, m_tab[:, first:], md_tab[:, first:], p, indptr, nbr, off,
                  marching, leader, internal, ff_paper, net, ext, noise, out_state, out_vu)  # fmt: skip
        g += ns
        if g >= end:
            break


@numba.njit(cache=CACHE)
def rk4_channel_segment(state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                        marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                        out_vu):  # fmt: skip
    """:func:`rk4_channel_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                          out_vu)  # fmt: skip


@numba.njit(cache=CACHE, parallel=True)
def rk4_channel_segment_parallel(state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr,
                                 off, marching, leader, internal, ff_paper, net, ext, noise, chan, alpha,
                                 out_state, out_vu):  # fmt: skip
    """:func:`rk4_channel_entry` for every batch entry on numba's thread pool: each entry draws from
    its own generator and writes its own rows, so the result is bitwise the serial one."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        rk4_channel_entry(b, state, step0, nsteps, h, every, per_exchange, m_tab, md_tab, p, indptr, nbr, off,
                          marching, leader, internal, ff_paper, net, ext, noise, chan, alpha, out_state,
                          out_vu)  # fmt: skip


@numba.njit(cache=CACHE)
def open_loop_rates(x, vu, l3, out):
    """Rates ``out`` ``(N, 4)`` of eq. (2) with β̇ = u at the state ``x`` ``(N, 4)`` (x, y, θ, β) and
    inputs ``vu`` ``(N, 2)`` (v [1/s], u [rad/s]): :func:`carform_mj.kinematics.pose_rate`, compiled."""
    for i in range(x.shape[0]):
        v = vu[i, 0]
        speed = l3[i] * math.cos(x[i, 3]) * v
        out[i, 0] = speed * math.cos(x[i, 2])
        out[i, 1] = speed * math.sin(x[i, 2])
        out[i, 2] = math.sin(x[i, 3]) * v
        out[i, 3] = vu[i, 1]


@numba.njit(cache=CACHE)
def open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                    out_vu):  # fmt: skip
    """Advance batch entry ``b`` of the ideal open loop ``nsteps`` RK4 steps in place (eq. 2).

    Row ``r`` of the entry's input table holds from global step ``starts[b, r]`` on (``starts``
    ``(B, K)`` increasing, padded with a step never reached): v = ``v_tab[b, r]`` [1/s] and the
    steering target ``beta_tab[b, r]`` [rad] ``(B, K, N)``. Over each step the steering rate is
    held at ``u = clip((target − β)/h, ±u_max)`` (``u_max`` ``(B, N)``, ``inf``: the target is
    reached in one step), :func:`carform_mj.kinematics.open_loop_steer_rate`. Recorded like
    :func:`rk4_entry`: at step s with ``s % every == 0``, the state and that step's inputs.
    """
    n = state.shape[1]
    k1 = np.empty((n, 4))
    k2 = np.empty((n, 4))
    k3 = np.empty((n, 4))
    k4 = np.empty((n, 4))
    tmp = np.empty((n, 4))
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
def open_loop_segment(state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                      out_vu):  # fmt: skip
    """:func:`open_loop_entry` for every batch entry, one after the other."""
    for b in range(state.shape[0]):
        open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                        out_vu)  # fmt: skip


@numba.njit(cache=CACHE, parallel=True)
def open_loop_segment_parallel(state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                               out_vu):  # fmt: skip
    """:func:`open_loop_entry` for every batch entry on numba's thread pool (bitwise the serial one)."""
    for j in numba.prange(state.shape[0]):
        b = np.int64(j)
        open_loop_entry(b, state, step0, nsteps, h, every, starts, v_tab, beta_tab, l3, u_max, out_state,
                        out_vu)  # fmt: skip
