"""The non-ideal network as the kernels see it: the law's view of a
:class:`carform_mj.network.Channel` (:func:`net_view`, a :class:`~carform_mj.kernels.NetView`), the
rest of its state (:func:`channel_state`, a :class:`~carform_mj.kernels.ChannelState`; both bundles
in :mod:`.bundles`), the own-pose measurement error, and the compiled exchange
(:func:`channel_exchange`, bit for bit :meth:`carform_mj.network.Channel.exchange`), its draw order
(:func:`exchange_draws`) and the warp backend's tables of draws (:func:`tabulate_draws`).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numba
import numpy as np

from .bundles import Cars, ChannelState, LoopState, MjIndex, NetView
from .cache import CACHE
from .layout import S_AX, S_AY, S_CT, S_ST, S_TX, S_TY
from .readout import measure_qpos

if TYPE_CHECKING:
    from carform_mj.network import Channel


def net_view(channel: Channel, noise: np.ndarray | None = None) -> NetView:
    """The :class:`~carform_mj.kernels.NetView` of ``channel``'s live arrays, which the law reads;
    ``noise``: the own-pose errors' array the exchange fills (default ``channel.noise``; the
    kinematic backend's ``(B, N, 5)`` one also holds the heading error's cos and sin)."""
    noise = channel.noise if noise is None else noise
    return NetView(channel.recv, channel.on, channel.use_own, channel.own, noise)


def channel_state(channel: Channel) -> ChannelState:
    """The :class:`~carform_mj.kernels.ChannelState` of ``channel``: views of its live arrays, its
    configurations' parameters per entry, and its generators, so that :func:`channel_exchange`
    continues it."""
    from numba.typed import List

    configs = channel.configs
    b, e = channel.recv.shape[:2]
    nsched = np.array([len(c.schedule) for c in configs], dtype=np.int64)
    sched_t = np.full((b, max(1, int(nsched.max()))), np.inf)
    sched_on = np.ones((b, sched_t.shape[1], e), dtype=np.bool_)
    for k, c in enumerate(configs):
        for j, (start, edges) in enumerate(c.schedule):
            sched_t[k, j], sched_on[k, j] = start, edges
    return ChannelState(
        history=channel.history,
        lag=np.ascontiguousarray(channel.lag, dtype=np.int64),
        own_lag=np.ascontiguousarray(channel.own_lag, dtype=np.int64),
        sender=np.ascontiguousarray(channel.sender, dtype=np.int64),
        receiver=np.ascontiguousarray(channel.receiver, dtype=np.int64),
        loss=np.array([c.loss for c in configs]),
        alpha_sigma=np.array([c.alpha_noise for c in configs]),
        pose_sigma=np.array([c.pose_noise for c in configs], dtype=np.float64).reshape(b, 3),
        radius=np.array([c.sensing_radius for c in configs]),
        sched_t=sched_t,
        sched_on=sched_on,
        nsched=nsched,
        period=float(channel.period),
        rngs=List(channel.generators),
    )


@numba.njit(cache=CACHE)
def measure_noisy(scratch, i, x, y, theta, noise, net, b):
    """Robot i's own measurement with pose error ``noise`` (x, y, θ): α becomes
    ``(p + n_xy) + R(n_θ)·(α − p)`` and the heading ``θ + n_θ`` (network.py), with α its own α of
    ``own_delay`` earlier when ``net`` has one. The true α stays in ``S_TX``, ``S_TY``."""
    c, s = math.cos(noise[2]), math.sin(noise[2])
    ax, ay = scratch[i, S_TX], scratch[i, S_TY]
    if net.use_own:
        ax, ay = net.own[b, i, 0], net.own[b, i, 1]
    dx, dy = ax - x, ay - y
    scratch[i, S_AX] = x + noise[0] + c * dx - s * dy
    scratch[i, S_AY] = y + noise[1] + s * dx + c * dy
    scratch[i, S_CT] = math.cos(theta + noise[2])
    scratch[i, S_ST] = math.sin(theta + noise[2])


@numba.njit(cache=CACHE)
def noisy_measurement(x, y, theta, ct, st, ax, ay, nx, ny, nt, c, s):
    """:func:`measure_noisy` on scalars: robot i's α ``(ax, ay)`` and heading θ (cos/sin ``ct``,
    ``st``) measured with the pose error ``(nx, ny, nt)`` (cos/sin ``c``, ``s``) about its rear
    axle ``(x, y)``: the measured α and cos, sin of θ + nt (without a heading error, the true ones:
    θ + 0 is θ, bitwise, but for θ = −0). Scalars only, so that the RK stage inlines it: a call with
    array arguments costs their reference counting at every robot and stage."""
    dx, dy = ax - x, ay - y
    mx = x + nx + c * dx - s * dy
    my = y + ny + s * dx + c * dy
    if nt == 0.0 and theta != 0.0:
        return mx, my, ct, st
    return mx, my, math.cos(theta + nt), math.sin(theta + nt)


@numba.njit(cache=CACHE)
def exchange_draws(rng, e, n):
    """THE draw order of one exchange from an entry's generator (:meth:`carform_mj.network.Channel.draw`
    in numpy): ``(E,)`` uniforms (an edge's message is lost below ``loss``), ``(E, 2)`` and ``(N, 3)``
    standard normals (the α noise and the own-pose errors before their σ)."""
    uniform = rng.random(e)
    jitter = rng.standard_normal((e, 2))
    pose = rng.standard_normal((n, 3))
    return uniform, jitter, pose


@numba.njit(cache=CACHE)
def tabulate_draws(rngs, loss, alpha_sigma, pose_sigma, count, lost, jitter, pose):
    """The draws of the next ``count`` exchanges of every entry b (its generator ``rngs[b]``, in
    exchange order, :func:`exchange_draws`), scaled as :func:`channel_exchange` and
    :meth:`carform_mj.network.Channel.draw` scale them (``loss``, ``alpha_sigma`` ``(B,)``,
    ``pose_sigma`` ``(B, 3)``), into ``lost`` ``(X, B, E)`` (1: lost), ``jitter`` ``(X, B, E, 2)``
    [m] and ``pose`` ``(X, B, N, 3)`` [m, m, rad], rows ``0 … count − 1``: the warp backend's
    device tables (:class:`carform_mj.mjwarp.network.DeviceChannel`)."""
    e, n = lost.shape[2], pose.shape[2]
    for b in range(lost.shape[1]):
        rng = rngs[b]
        for x in range(count):
            uniform, normal, errors = exchange_draws(rng, e, n)
            for q in range(e):
                lost[x, b, q] = 1 if uniform[q] < loss[b] else 0
                jitter[x, b, q, 0] = normal[q, 0] * alpha_sigma[b]
                jitter[x, b, q, 1] = normal[q, 1] * alpha_sigma[b]
            for i in range(n):
                for d in range(3):
                    pose[x, b, i, d] = errors[i, d] * pose_sigma[b, d]


@numba.njit(cache=CACHE)
def channel_exchange(b, k, t, alpha, net, chan):
    """Exchange ``k`` (at time ``t`` [s]) of entry ``b`` given every robot's true α ``(N, 2)`` now:
    :meth:`carform_mj.network.Channel.exchange`, compiled, bit for bit (the same draws from the
    entry's generator in the same order: losses, α noise, pose noise; the same arithmetic), into
    ``net`` (:class:`~carform_mj.kernels.NetView`) and ``chan``
    (:class:`~carform_mj.kernels.ChannelState`). A ``(B, N, 5)`` ``net.noise`` also gets the cos
    and sin of each heading error (:func:`closed_loop_rates`)."""
    noise = net.noise
    history, depth = chan.history, chan.history.shape[1]
    n, e = alpha.shape[0], chan.sender.shape[0]
    slot_now = k % depth
    for i in range(n):
        for d in range(2):
            if k == 0:  # every slot: α(0) until real messages arrive
                for slot in range(depth):
                    history[b, slot, i, d] = alpha[i, d]
            else:
                history[b, slot_now, i, d] = alpha[i, d]
    uniform, jitter, pose = exchange_draws(chan.rngs[b], e, n)
    lost = uniform < chan.loss[b]
    for i in range(n):
        for d in range(3):
            noise[b, i, d] = pose[i, d] * chan.pose_sigma[b, d]
        if noise.shape[2] == 5:  # held until the next exchange: computed once, not per RK stage
            noise[b, i, 3], noise[b, i, 4] = math.cos(noise[b, i, 2]), math.sin(noise[b, i, 2])
    own = (k - min(chan.own_lag[b], k)) % depth
    for i in range(n):
        net.own[b, i, 0] = history[b, own, i, 0]
        net.own[b, i, 1] = history[b, own, i, 1]
    current = -1
    if chan.nsched[b] > 0:  # the last schedule entry started by t (np.searchsorted, side "right")
        x = t + 1e-9 * chan.period
        for j in range(chan.nsched[b]):
            if chan.sched_t[b, j] <= x:
                current = j
    for q in range(e):
        if k == 0 or not lost[q]:
            slot = (k - min(chan.lag[b, q], k)) % depth
            j = chan.sender[q]
            net.recv[b, q, 0] = history[b, slot, j, 0] + jitter[q, 0] * chan.alpha_sigma[b]
            net.recv[b, q, 1] = history[b, slot, j, 1] + jitter[q, 1] * chan.alpha_sigma[b]
        on = True
        if current >= 0:
            on = chan.sched_on[b, current, q]
        if math.isfinite(chan.radius[b]):
            i, j = chan.receiver[q], chan.sender[q]
            on = on and np.hypot(alpha[i, 0] - alpha[j, 0], alpha[i, 1] - alpha[j, 1]) <= chan.radius[b]
        net.on[b, q] = on


@numba.njit(cache=CACHE)
def measure_exchange(active, qpos, feedback, index, cars, loop, k, t, net, chan):
    """The physics loop's channel step before the law: :func:`measure_qpos` (into ``loop.pose``,
    ``loop.alpha``), then, unless ``k`` is −1, exchange ``k`` at time ``t`` [s] of every active
    simulation (:func:`channel_exchange` of the measured α) -- one call where the loop measured,
    then ran the channel in numpy. ``index``, ``cars``, ``loop``: the bundles or plain tuples of
    their fields (:mod:`.bundles`: this runs every control period)."""
    index, cars, loop = MjIndex(*index), Cars(*cars), LoopState(*loop)
    measure_qpos(active, qpos, feedback, index, cars, loop)
    if k >= 0:
        for b in range(qpos.shape[0]):
            if active[b]:
                channel_exchange(b, k, t, loop.alpha[b], net, chan)
