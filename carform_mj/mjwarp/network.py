"""The non-ideal ``[network]`` on the device: the channel's exchange as a Warp kernel.

The port of :func:`carform_mj.kernels.channel_exchange` (and so of
:meth:`carform_mj.network.Channel.exchange`) for the worlds of one MuJoCo Warp model, in float32.
The random draws stay on the host, from the very generators of the batch's
:class:`~carform_mj.network.Channel` and in its order (:meth:`~carform_mj.network.Channel.draw`),
so that a world draws exactly what its C physics rollout draws: at every block of control instants
where the loop tabulates m(t), :meth:`DeviceChannel.tabulate` also tabulates the draws of every
exchange in the block (and each exchange's schedule row, from its float64 time) and uploads them.
On the device, :func:`exchange` runs between the control period's :func:`~.control.measure` and
:func:`~.control.command`; a device table says, per control instant of the block, which exchange
(if any) it runs, so that the whole period is one capturable launch sequence with nothing
host-side per period.

The device state, the law's view of the channel (:attr:`DeviceChannel.recv`, :attr:`~DeviceChannel.on`,
:attr:`~DeviceChannel.noise`, :attr:`~DeviceChannel.own`) and the history ring, is the
:class:`~carform_mj.kernels.NetView` and :class:`~carform_mj.kernels.ChannelState` of the numba
kernels; :func:`~.control.command` reads the view.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from carform_mj import kernels
from carform_mj.network import Channel


@wp.kernel
def exchange(
    active: wp.array(dtype=int),
    clock: wp.array(dtype=int),
    row_exchange: wp.array(dtype=int),
    exchange_index: wp.array(dtype=int),
    lost: wp.array3d(dtype=int),
    jitter: wp.array4d(dtype=float),
    pose_noise: wp.array4d(dtype=float),
    current: wp.array2d(dtype=int),
    sched_on: wp.array3d(dtype=int),
    lag: wp.array2d(dtype=int),
    own_lag: wp.array(dtype=int),
    radius: wp.array(dtype=float),
    sender: wp.array(dtype=int),
    receiver: wp.array(dtype=int),
    alpha: wp.array3d(dtype=float),
    history: wp.array4d(dtype=float),
    recv: wp.array3d(dtype=float),
    on: wp.array2d(dtype=int),
    noise: wp.array3d(dtype=float),
    own: wp.array2d(dtype=wp.vec2),
):
    """World w's exchange at this control period, if its row ``clock[0]`` of ``row_exchange`` has
    one (x ≥ 0: the x-th exchange of the block, global index ``exchange_index[x]``): the true α
    ``(W, N, 2)`` [m] into the ``history`` ring ``(W, D, N, 2)`` (every slot at exchange 0), each
    edge's message of ``lag`` exchanges before plus its α noise ``jitter[x]`` into ``recv``
    ``(W, E, 2)`` unless ``lost[x]``, the own-pose errors ``pose_noise[x]`` into ``noise``
    ``(W, N, 3)``, the own α of ``own_lag`` exchanges before into ``own`` ``(W, N)``, and ``on``
    ``(W, E)``: the edge in the schedule's row ``current[x, w]`` (−1: no schedule) and within
    ``radius`` [m] (inf: any distance) on the true α. ``dim=W`` (a world's edges read the robots'
    ring slots that its own thread wrote)."""
    w = wp.tid()
    if active[w] == 0:
        return
    x = row_exchange[clock[0]]
    if x < 0:
        return
    k = exchange_index[x]
    depth = history.shape[1]
    n = alpha.shape[1]
    slot_now = k % depth
    for i in range(n):
        for d in range(2):
            if k == 0:  # every slot: α(0) until real messages arrive
                for slot in range(depth):
                    history[w, slot, i, d] = alpha[w, i, d]
            else:
                history[w, slot_now, i, d] = alpha[w, i, d]
        for d in range(3):
            noise[w, i, d] = pose_noise[x, w, i, d]
    own_slot = (k - wp.min(own_lag[w], k)) % depth
    for i in range(n):
        own[w, i] = wp.vec2(history[w, own_slot, i, 0], history[w, own_slot, i, 1])
    row = current[x, w]
    limit = radius[w]
    for q in range(sender.shape[0]):
        j = sender[q]
        if k == 0 or lost[x, w, q] == 0:
            slot = (k - wp.min(lag[w, q], k)) % depth
            recv[w, q, 0] = history[w, slot, j, 0] + jitter[x, w, q, 0]
            recv[w, q, 1] = history[w, slot, j, 1] + jitter[x, w, q, 1]
        used = int(1)
        if row >= 0:
            used = sched_on[w, row, q]
        if wp.isfinite(limit):
            r = receiver[q]
            dx = alpha[w, r, 0] - alpha[w, j, 0]
            dy = alpha[w, r, 1] - alpha[w, j, 1]
            if wp.sqrt(dx * dx + dy * dy) > limit:
                used = 0
        on[w, q] = used


class DeviceChannel:
    """A batch's :class:`~carform_mj.network.Channel` on a warp device: its state and draw tables.

    The host ``channel`` keeps only its role as the source of the draws (its generators, advanced by
    :meth:`tabulate`); its own arrays are not updated.

    Attributes:
        recv: ``(W, E, 2)`` the last α received over each edge [m] (float32).
        on: ``(W, E)`` int, whether each edge is in use.
        noise: ``(W, N, 3)`` each robot's own-pose error (x, y [m], θ [rad]).
        own: ``(W, N)`` vec2, each robot's own α of ``own_delay`` before [m] (read with
            :attr:`use_own`).
        use_own: whether any world has an ``own_delay`` (then every world's law uses :attr:`own`, as
            the numba step does: the batch's channel decides).
        history: ``(W, D, N, 2)`` the ring of the last D exchanges' true α [m].

    Args:
        channel: the batch's channel (:func:`carform_mj.backends.physics.batch_channel`).
        num_robots: N.
        per_exchange: control periods per exchange.
        control_dt: the control period [s] (exchange ``k // per_exchange`` runs at ``k·control_dt``).
        block: the control instants tabulated at once (the loop's block).
        device: the warp device.
    """

    def __init__(self, channel: Channel, num_robots: int, per_exchange: int, control_dt: float,
                 block: int, device: wp.context.Device | str | None = None) -> None:  # fmt: skip
        w, e, n = channel.recv.shape[0], channel.recv.shape[1], num_robots
        self.channel, self.per_exchange, self.control_dt, self.block = (
            channel,
            per_exchange,
            control_dt,
            block,
        )
        self.use_own = channel.use_own
        depth = channel.history.shape[1]
        nx = -(-block // per_exchange) + 1  # the most exchanges a block of instants can hold
        f32, i32 = np.float32, np.int32
        self.history = wp.zeros((w, depth, n, 2), dtype=float, device=device)
        self.recv = wp.zeros((w, e, 2), dtype=float, device=device)
        self.on = wp.array(np.ones((w, e), dtype=i32), dtype=int, device=device)
        self.noise = wp.zeros((w, n, 3), dtype=float, device=device)
        self.own = wp.zeros((w, n), dtype=wp.vec2, device=device)
        self.row_exchange = wp.array(np.full(block, -1, dtype=i32), dtype=int, device=device)
        self.exchange_index = wp.zeros(nx, dtype=int, device=device)
        self.lost = wp.zeros((nx, w, e), dtype=int, device=device)
        self.jitter = wp.zeros((nx, w, e, 2), dtype=float, device=device)
        self.pose_noise = wp.zeros((nx, w, n, 3), dtype=float, device=device)
        self.current = wp.zeros((nx, w), dtype=int, device=device)
        nsched = max([1, *(len(c.schedule) for c in channel.configs)])
        sched_on = np.ones((w, nsched, e), dtype=i32)
        for b, c in enumerate(channel.configs):
            for j, (_, edges) in enumerate(c.schedule):
                sched_on[b, j] = edges
        self._static = [
            wp.array(sched_on, dtype=int, device=device),
            wp.array(channel.lag.astype(i32), dtype=int, device=device),
            wp.array(channel.own_lag.astype(i32), dtype=int, device=device),
            wp.array(
                np.array([c.sensing_radius for c in channel.configs], dtype=f32), dtype=float, device=device
            ),
            wp.array(channel.sender.astype(i32), dtype=int, device=device),
            wp.array(channel.receiver.astype(i32), dtype=int, device=device),
        ]
        self._num = (w, e, n, nx)
        self._scheduled = any(c.schedule for c in channel.configs)
        state = kernels.channel_state(channel)
        self._rngs, self._sigmas = state.rngs, (state.loss, state.alpha_sigma, state.pose_sigma)

    def tabulate(self, k0: int) -> None:
        """The draws of every exchange at control instants ``k0 … k0 + block − 1``, every world's
        from its generator in exchange order (:func:`carform_mj.kernels.tabulate_draws`, the order
        of :meth:`carform_mj.network.Channel.draw`), with each exchange's schedule row, uploaded
        into the device tables (the same arrays: a captured period stays valid)."""
        w, e, n, nx = self._num
        pe = self.per_exchange
        first = -(-k0 // pe) * pe  # the block's first instant with an exchange
        instants = range(first, k0 + self.block, pe)
        rows = np.full(self.block, -1, dtype=np.int32)
        index = np.zeros(nx, dtype=np.int32)
        lost = np.zeros((nx, w, e), dtype=np.int32)
        jitter = np.zeros((nx, w, e, 2))
        pose = np.zeros((nx, w, n, 3))
        current = np.full((nx, w), -1, dtype=np.int32)
        for x, k in enumerate(instants):
            rows[k - k0], index[x] = x, k // pe
            if self._scheduled:
                for b in range(w):
                    current[x, b] = self.channel.schedule_entry(b, k * self.control_dt)
        # per world, its exchanges in order: its stream as the C loop draws it (compiled: the
        # channel's draw order, Channel.draw, at a fraction of a microsecond per exchange and world)
        kernels.tabulate_draws(self._rngs, *self._sigmas, len(instants), lost, jitter, pose)
        self.row_exchange.assign(rows)
        self.exchange_index.assign(index)
        self.lost.assign(lost)
        self.jitter.assign(jitter.astype(np.float32))
        self.pose_noise.assign(pose.astype(np.float32))
        self.current.assign(current)

    def launch(self, active: wp.array, clock: wp.array, alpha: wp.array) -> None:
        """This control period's exchange (if its row has one) on the measured true α ``(W, N, 2)``."""
        wp.launch(exchange, dim=self._num[0], inputs=[active, clock, self.row_exchange, self.exchange_index,
                                                      self.lost, self.jitter, self.pose_noise, self.current,
                                                      *self._static, alpha, self.history, self.recv, self.on,
                                                      self.noise, self.own])  # fmt: skip


def placeholders(device: wp.context.Device | str | None = None) -> tuple[wp.array, ...]:
    """Stand-ins for :func:`~.control.command`'s network arguments without a channel:
    ``(recv, on, noise, own)`` of one world and one edge/robot, never read."""
    return (
        wp.zeros((1, 1, 2), dtype=float, device=device),
        wp.ones((1, 1), dtype=int, device=device),
        wp.zeros((1, 1, 3), dtype=float, device=device),
        wp.zeros((1, 1), dtype=wp.vec2, device=device),
    )
