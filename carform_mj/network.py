"""Imperfect sensing and communication: what each robot knows of its neighbours' α (docs/network.md).

The paper assumes every robot knows its neighbours' α exactly and at once. Here a
:class:`Channel` stands between the robots for B simulations of one graph: every
``network.period`` each robot's α is sent over every graph edge ``(j → i)`` and robot i's law uses
the last value it received, held until the next exchange. Per edge and exchange:

* **delay**: the value robot i receives was sent ``delay`` seconds earlier (a whole number of
  periods; before the first message has arrived, i holds α_j(0), as if the robots had met at the
  start);
* **loss**: with probability ``loss`` the message is lost and i keeps its previous value;
* **noise**: a received value carries Gaussian noise of σ ``alpha_noise`` [m] per axis;
* **sensing radius**: the edge exists only while ``|α_i − α_j| ≤ sensing_radius`` (true
  positions at the exchange); an absent edge drops out of robot i's consensus sum;
* **switching topology**: ``schedule`` switches the set of edges in use at given times;
* **own latency** (``own_delay``): robot i's law uses its own α from ``own_delay`` earlier as well
  (a sensing or processing latency of the whole loop), held like the messages.

Each robot's own pose is measured with Gaussian noise ``pose_noise = (σx, σy, σθ)``, drawn at
every exchange and held: its own α becomes ``(p + n_xy) + R(n_θ)·(α − p)`` (p the rear-axle
midpoint) and the decoupling matrix uses ``θ + n_θ``. The cars themselves move with their true
state; the avoidance field (:mod:`carform_mj.control`) senses the true α of the others.

Everything random is drawn from one generator per simulation seeded by the scenario's ``seed``
(stream ``[seed, NETWORK_STREAM]``, independent of the other uses of the seed), in a fixed order
per exchange (losses, α noise, pose noise), so a rollout is bitwise reproducible and a batch
entry equals its single rollout. With every imperfection off (:attr:`NetworkConfig.ideal`) the
channel is not used at all: the results are exactly the plain law's.

Pure numpy; the compiled kernels read the channel's ``recv``, ``on`` and ``noise`` arrays.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from carform_mj import validation as cfg
from carform_mj.graph import FormationGraph
from carform_mj.validation import is_multiple

NETWORK_STREAM = 0x6E6574  # "net": the network's random stream of a scenario seed
_EVERY = "a whole multiple of `period`, ≤ `duration`"
NETWORK_DOCS = {
    "period": cfg.Key("float", "s", "exchange period: every period each robot's α is sent over every edge",
                      low=0.0, open_low=True, note="a whole multiple of `sim.dt` and `physics.control_dt`"),
    "delay": cfg.Key("float", "s", "delay of every edge's messages", default="`0`", low=0.0, note=_EVERY),
    "delays": cfg.Key("[[j, i, seconds], ...]", "s", "per-edge overrides of `delay` (edges of the formation "
                      "graph)", default="`[]`", note=_EVERY),
    "own_delay": cfg.Key("float", "s", "latency of each robot's own α in its law", low=0.0, note=_EVERY),
    "loss": cfg.Key("float", "", "probability that a message (one edge, one exchange) is lost; the last "
                    "value received is held", low=0.0, high=1.0, open_high=True),
    "alpha_noise": cfg.Key("float", "m", "σ of the Gaussian noise on every received α", low=0.0),
    "pose_noise": cfg.Key("[σx, σy, σθ]", "m, m, rad", "σ of the noise on each robot's own measured x, y "
                          "and θ, drawn every exchange and held", note="each ≥ 0"),
    "sensing_radius": cfg.Key("float", "m", "an edge exists only while its robots' α are within this "
                              "distance", low=0.0, open_low=True),
    "schedule": cfg.Key("array of tables", "", "switching topology: `[[network.schedule]]` rows "
                        "`{ t, edges }` (below)", default="none: every edge, always"),
}  # fmt: skip
"""What each key of ``[network]`` means (:class:`carform_mj.validation.Key`; docs/scenario-reference.md)."""
SCHEDULE_DOCS = {
    "t": cfg.Key("float", "s", "from when the row's edges are in use", required=True, low=0.0,
                 note="the first row at 0, then increasing"),
    "edges": cfg.Key("[[j, i], ...]", "", "the edges in use (edges of the formation graph); the others are "
                     "not", required=True),
}  # fmt: skip
"""The keys of a ``[[network.schedule]]`` row."""


@dataclass(frozen=True)
class NetworkConfig:
    """``[network]``: imperfect sensing and communication of the neighbours' α (docs/network.md).

    Messages (each robot's α) are exchanged every ``period``; a robot's law uses, for every graph
    edge, the last value it received, held between exchanges. Its own α is measured continuously.

    Attributes:
        period: exchange period [s]; a multiple of ``sim.dt`` and of ``physics.control_dt``.
        delay: ``(E,)`` per-edge delay [s], each a whole multiple of ``period`` (``delay`` sets all,
            ``delays = [[j, i, seconds], ...]`` overrides single edges).
        own_delay: latency [s] of each robot's own α in its law (a multiple of ``period``): with it
            the law acts on ``α_i(t − own_delay)`` too, the classical delayed consensus whose gain
            is bounded (docs/network.md); 0: its own α is current.
        loss: probability that one edge's message of one exchange is lost (the last received
            value is held).
        alpha_noise: σ [m] of the Gaussian noise on every received α.
        pose_noise: ``(3,)`` σ of the noise on the robot's own measured x, y [m] and θ [rad],
            drawn per exchange and held.
        sensing_radius: an edge exists only while its two robots' α are within this distance [m].
        schedule: switching topology: ``((t_start, (E,) bool active edges), ...)``, t increasing
            from 0; the edges are those of the formation graph.
    """

    period: float = 0.02
    delay: tuple[float, ...] = ()
    own_delay: float = 0.0
    loss: float = 0.0
    alpha_noise: float = 0.0
    pose_noise: tuple[float, float, float] = (0.0, 0.0, 0.0)
    sensing_radius: float = math.inf
    schedule: tuple[tuple[float, tuple[bool, ...]], ...] = ()

    KEYS = tuple(NETWORK_DOCS)

    @property
    def ideal(self) -> bool:
        """No imperfection at all: the plain law, continuously informed (the network is bypassed)."""
        return (
            not any(self.delay)
            and self.own_delay == 0.0
            and self.loss == 0.0
            and self.alpha_noise == 0.0
            and not any(self.pose_noise)
            and math.isinf(self.sensing_radius)
            and not self.schedule
        )

    @classmethod
    def from_config(cls, table: Mapping[str, Any], graph: FormationGraph, where: str = "network"
                    ) -> NetworkConfig:  # fmt: skip
        cfg.check_keys(table, cls.KEYS, where)
        period = cfg.get_float(table, "period", where, cls.period, positive=True, unit="s")
        edges = [tuple(int(x) for x in e) for e in graph.edges.tolist()]
        slot = {(j, i): q for q, (j, i) in enumerate(edges)}

        def edge_of(pair: Any, key: str) -> int:
            if (
                not isinstance(pair, list | tuple)
                or len(pair) < 2
                or not all(isinstance(x, int) and not isinstance(x, bool) for x in pair[:2])
            ):
                raise cfg.key_error(where, key, f"expected [j, i, ...] with robot numbers, got {pair!r}")
            j, i = pair[0] - 1, pair[1] - 1
            if (j, i) not in slot:
                message = f"[{pair[0]}, {pair[1]}] is not an edge of the formation graph"
                raise cfg.key_error(where, key, f"{message} (edges are [j, i]: robot i uses α_j)")
            return slot[(j, i)]

        def multiple(value: float, key: str) -> float:
            if not is_multiple(value, period) and value != 0.0:
                message = f"{value} s must be a whole multiple of network.period = {period}"
                raise cfg.key_error(where, key, message)
            return value

        base = multiple(cfg.get_float(table, "delay", where, 0.0, nonnegative=True, unit="s"), "delay")
        delay = [base] * len(edges)
        overrides = table.get("delays", [])
        if not isinstance(overrides, list):
            raise cfg.key_error(where, "delays", "expected a list of [j, i, seconds]")
        for entry in overrides:
            q = edge_of(entry, "delays")
            if len(entry) != 3 or not isinstance(entry[2], int | float) or not entry[2] >= 0:
                raise cfg.key_error(where, "delays", f"expected [j, i, seconds >= 0], got {entry!r}")
            delay[q] = multiple(float(entry[2]), "delays")
        loss = cfg.get_float(table, "loss", where, 0.0, nonnegative=True)
        if loss >= 1.0:
            raise cfg.key_error(where, "loss", f"must be a probability below 1, got {loss}")
        pose_noise = cfg.get_array(table, "pose_noise", where, (3,), what="[σx, σy, σθ]")
        if pose_noise is None:
            pose_noise = np.zeros(3)
        if (pose_noise < 0).any():
            raise cfg.key_error(where, "pose_noise", f"σ must be >= 0, got {pose_noise.tolist()}")
        schedule = []
        entries = table.get("schedule", [])
        if not isinstance(entries, list):
            raise cfg.key_error(where, "schedule", "expected a list of {t = seconds, edges = [[j, i], ...]}")
        for k, entry in enumerate(entries):
            at = f"{where}.schedule[{k + 1}]"
            if not isinstance(entry, Mapping):
                raise ValueError(f"{at}: expected a table {{t = seconds, edges = [[j, i], ...]}}")
            cfg.check_keys(entry, SCHEDULE_DOCS, at)
            t0 = cfg.get_float(entry, "t", at, required=True, nonnegative=True, unit="s")
            if (k == 0 and t0 != 0.0) or (k > 0 and t0 <= schedule[-1][0]):
                raise cfg.key_error(at, "t", "the first entry starts at 0 and the times increase")
            active = [False] * len(edges)
            pairs = entry.get("edges")
            if not isinstance(pairs, list):
                raise cfg.key_error(at, "edges", "expected a list of [j, i] edges of the formation graph")
            for pair in pairs:
                active[edge_of(pair, f"schedule[{k + 1}].edges")] = True
            schedule.append((t0, tuple(active)))
        own = multiple(cfg.get_float(table, "own_delay", where, 0.0, nonnegative=True, unit="s"), "own_delay")
        return cls(
            period=period,
            delay=tuple(delay),
            own_delay=own,
            loss=loss,
            alpha_noise=cfg.get_float(table, "alpha_noise", where, 0.0, nonnegative=True, unit="m"),
            pose_noise=tuple(float(x) for x in pose_noise),
            sensing_radius=cfg.get_float(table, "sensing_radius", where, math.inf, positive=True, unit="m"),
            schedule=tuple(schedule),
        )


class Channel:
    """The message exchange of B simulations on one formation graph.

    Attributes (read by the kernels between exchanges):
        recv: ``(B, E, 2)`` the last α received over each edge [m].
        on: ``(B, E)`` whether each edge is in use.
        noise: ``(B, N, 3)`` each robot's own-pose measurement error (x, y [m], θ [rad]).
        own: ``(B, N, 2)`` each robot's own α as its law uses it with ``own_delay`` (else unused).
        use_own: whether any simulation has an ``own_delay``.
    """

    def __init__(self, configs: Sequence[NetworkConfig], graph: FormationGraph, seeds: Sequence[int]) -> None:
        if len(configs) != len(seeds):
            raise ValueError(f"seeds: {len(seeds)} seeds for {len(configs)} network configurations")
        periods = {c.period for c in configs}
        if len(periods) != 1:
            raise ValueError(f"network.period: a batch shares one exchange period, got {sorted(periods)}")
        self.period = periods.pop()
        self.configs = list(configs)
        b, e, n = len(configs), graph.num_edges, graph.n
        self.sender = graph.edges[:, 0].copy()
        self.receiver = graph.edges[:, 1].copy()
        self.lag = np.array([[round(d / self.period) for d in c.delay] for c in configs], dtype=np.int64)
        self.lag = self.lag.reshape(b, e)
        self.own_lag = np.array([round(c.own_delay / self.period) for c in configs], dtype=np.int64)
        self.use_own = bool(self.own_lag.any())
        depth = int(max(self.lag.max(initial=0), self.own_lag.max(initial=0))) + 1
        self.history = np.zeros((b, depth, n, 2))
        self.recv = np.zeros((b, e, 2))
        self.on = np.ones((b, e), dtype=np.bool_)
        self.noise = np.zeros((b, n, 3))
        self.own = np.zeros((b, n, 2))
        self._rng = [np.random.default_rng([int(s), NETWORK_STREAM]) for s in seeds]
        self._loss = np.array([c.loss for c in configs])
        self._alpha_sigma = np.array([c.alpha_noise for c in configs])
        self._pose_sigma = np.array([c.pose_noise for c in configs])
        self._radius = np.array([c.sensing_radius for c in configs])
        self.exchanges = 0

    @property
    def generators(self) -> list[np.random.Generator]:
        """Each simulation's random stream; :func:`carform_mj.kernels.channel_exchange` draws from
        the same objects, so the compiled exchange and :meth:`exchange` continue each other."""
        return self._rng

    def draw(self, b: int, num_edges: int, num_robots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One exchange's random draws of simulation ``b``, from its generator in THE order (losses,
        α noise, pose noise) that :meth:`exchange` and :func:`carform_mj.kernels.channel_exchange`
        draw them: ``lost`` ``(E,)`` bool, the α noise ``(E, 2)`` [m] and the own-pose errors
        ``(N, 3)`` (x, y [m], θ [rad]), scaled by the configuration's σ. The warp backend's device tables
        (:func:`carform_mj.kernels.tabulate_draws`, compiled) are tested against it."""
        rng = self._rng[b]
        lost = rng.random(num_edges) < self._loss[b]
        jitter = rng.standard_normal((num_edges, 2)) * self._alpha_sigma[b]
        noise = rng.standard_normal((num_robots, 3)) * self._pose_sigma[b]
        return lost, jitter, noise

    def schedule_entry(self, b: int, t: float) -> int:
        """The row of simulation ``b``'s ``schedule`` in use at time ``t`` [s] (the last that starts
        by ``t``, to 1e-9 of a period), or −1 without a schedule."""
        schedule = self.configs[b].schedule
        if not schedule:
            return -1
        start = [s for s, _ in schedule]
        return int(np.searchsorted(start, t + 1e-9 * self.period, "right")) - 1

    def exchange(self, t: float, alpha: np.ndarray, active: np.ndarray | None = None) -> None:
        """The exchange at time ``t`` [s], given every robot's true α ``(B, N, 2)`` [m] now.

        ``active`` ``(B,)`` skips simulations that have stopped (their random streams stay put).
        """
        k = self.exchanges
        depth = self.history.shape[1]
        b_all, e = self.recv.shape[:2]
        n = alpha.shape[1]
        for b in range(b_all):
            if active is not None and not active[b]:
                continue
            if k == 0:
                self.history[b] = alpha[b]  # every slot: α(0) until real messages arrive
            else:
                self.history[b, k % depth] = alpha[b]
            lost, jitter, self.noise[b] = self.draw(b, e, n)
            slot = (k - np.minimum(self.lag[b], k)) % depth
            sent = self.history[b, slot, self.sender]
            self.own[b] = self.history[b, (k - min(int(self.own_lag[b]), k)) % depth]
            update = np.ones(e, dtype=bool) if k == 0 else ~lost
            self.recv[b, update] = sent[update] + jitter[update]
            on = np.ones(e, dtype=bool)
            current = self.schedule_entry(b, t)
            if current >= 0:
                on &= np.asarray(self.configs[b].schedule[current][1])
            if np.isfinite(self._radius[b]):
                gap = alpha[b, self.receiver] - alpha[b, self.sender]
                on &= np.hypot(gap[:, 0], gap[:, 1]) <= self._radius[b]
            self.on[b] = on
        self.exchanges += 1


def batch_channel(configs: Sequence[NetworkConfig], graph: FormationGraph, seeds: Sequence[int],
                  control_dt: float) -> tuple[Channel | None, int]:  # fmt: skip
    """The :class:`Channel` of a batch of simulations (``None`` where every configuration is ideal)
    and the control periods of ``control_dt`` [s] per exchange (0 without one): the physics loop's
    and the warp loop's, so that both draw from the same generators.

    Raises:
        ValueError: where only some of the configurations are ideal.
    """
    if is_ideal(configs):
        return None, 0
    if any(c.ideal for c in configs):
        raise ValueError("scenarios: a batch runs a [network] channel for every entry or for none")
    channel = Channel(configs, graph, seeds)
    return channel, round(channel.period / control_dt)


def is_ideal(configs: Sequence[NetworkConfig]) -> bool:
    """True when no configuration has any imperfection: the plain law runs without a channel."""
    return all(c.ideal for c in configs)
