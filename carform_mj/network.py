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

from collections.abc import Sequence

import numpy as np

from carform_mj.graph import FormationGraph
from carform_mj.scenario import NetworkConfig

NETWORK_STREAM = 0x6E6574  # "net": the network's random stream of a scenario seed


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
            rng = self._rng[b]
            lost = rng.random(e) < self._loss[b]
            jitter = rng.standard_normal((e, 2)) * self._alpha_sigma[b]
            self.noise[b] = rng.standard_normal((n, 3)) * self._pose_sigma[b]
            slot = (k - np.minimum(self.lag[b], k)) % depth
            sent = self.history[b, slot, self.sender]
            self.own[b] = self.history[b, (k - min(int(self.own_lag[b]), k)) % depth]
            update = np.ones(e, dtype=bool) if k == 0 else ~lost
            self.recv[b, update] = sent[update] + jitter[update]
            on = np.ones(e, dtype=bool)
            cfg = self.configs[b]
            if cfg.schedule:
                start = [s for s, _ in cfg.schedule]
                current = int(np.searchsorted(start, t + 1e-9 * self.period, "right")) - 1
                on &= np.asarray(cfg.schedule[current][1])
            if np.isfinite(self._radius[b]):
                gap = alpha[b, self.receiver] - alpha[b, self.sender]
                on &= np.hypot(gap[:, 0], gap[:, 1]) <= self._radius[b]
            self.on[b] = on
        self.exchanges += 1


def is_ideal(configs: Sequence[NetworkConfig]) -> bool:
    """True when no configuration has any imperfection: the plain law runs without a channel."""
    return all(c.ideal for c in configs)
