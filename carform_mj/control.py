"""The paper's decentralized formation and marching laws on the control point α (eq. 13-20).

Desired α-velocities (docs/conventions.md corrects the feedforward sign of eq. 15/18):

* formation (13)/(17): ``α̇_i = −k Σ_{j∈N_i} (α_i − α_j − c_ji)`` for every robot i;
* marching, corrected: ``α̇_i = −k Σ_{j∈N_i} (α_i − α_j − c_ji) + ṁ(t)`` for followers and
  ``α̇_n = −k [Σ_{j∈N_n} (α_n − α_j − c_jn) + (α_n − m(t))] + ṁ(t)`` for the leader n. With
  ``e_i = α_i − m(t) − d_i`` this gives exactly ``ė = −k (L + E_n) e``;
* marching, paper-literal (``feedforward="paper"``, eq. 15 as printed):
  ``(v, u) = −(k/2) A⁻¹ (∂γ_i/∂α_i + ṁ)``, i.e. the feedforward term becomes ``−(k/2)·ṁ``, which
  never tracks a moving m(t). Kept only to reproduce the slip.

The inputs follow from the decoupling matrix, ``(v, u) = A⁻¹(θ_i, β_i)·α̇_i``, then optional
actuator limits, then the steering anti-windup of eq. (19)-(20):
``β̇_i = u_i − k_s (β_i − sat(β_i))`` where β_i is the controller's steering state and
``sat(β_i)`` the physical wheel angle.

Which steering angle enters A and α is not said in the paper. ``steer_feedback="physical"``
(default) uses the measured wheel angle ``sat(β_i)``: α is then the real control point of the car
and the controller works on measured quantities only. ``"internal"`` uses the anti-windup state.
``"commanded"`` uses its saturation, the angle the steering servo is told to reach: in the ideal
model that is the wheel itself (``"physical"``); on a physical car it keeps the servo's lag out
of the loop (the saturation-aware law's default, docs/laws.md).

Decentralized by construction: row i of every function below reads only robot i's own state,
the α of its neighbours N_i (edges of the graph sorted by receiving robot) and -- leader only --
m(t). ṁ(t) is known to every robot, as in the paper.

Shapes: ``(..., N, k)`` with any leading batch dimensions; per-robot parameters broadcast against
``(..., N)``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from carform_mj import carmodel
from carform_mj.graph import FormationGraph

FEEDFORWARD = ("corrected", "paper")
LAWS = ("paper", "saturation_aware")
STEER_FEEDBACK = ("physical", "internal", "commanded")
MODES = ("formation", "marching")


def sat(beta: ArrayLike, limit: ArrayLike) -> np.ndarray:
    """Steering saturation, eq. (20): clip β to ``[−b*, b*]`` (``limit = inf`` means none)."""
    limit = np.asarray(limit, dtype=np.float64)
    return np.clip(np.asarray(beta, dtype=np.float64), -limit, limit)


def consensus_term(
    alpha: ArrayLike,
    graph: FormationGraph,
    *,
    received: ArrayLike | None = None,
    on: ArrayLike | None = None,
) -> np.ndarray:
    """``Σ_{j∈N_i} (α_i − α_j − c_ji)`` for every robot i (``½ ∂γ_i/∂α_i`` of eq. 14).

    Args:
        alpha: ``(..., N, 2)`` [m]: each robot's own α.
        graph: the formation graph (edges ``(j, i)`` sorted by receiving robot i).
        received: ``(..., E, 2)`` [m]: the α_j robot i last received over each edge (a
            :class:`carform_mj.network.Channel`); ``None``: the neighbours' current ``alpha``.
        on: ``(..., E)`` bool: the edges in use; an edge that is off drops out of its sum.

    Returns:
        ``(..., N, 2)`` [m]. Row i is a sum over robot i's own edges only, in a fixed order, so it
        is bitwise independent of every robot outside ``N_i ∪ {i}``.
    """
    alpha = np.asarray(alpha, dtype=np.float64)
    if graph.num_edges == 0:
        return np.zeros_like(alpha)
    j, i = graph.edges[:, 0], graph.edges[:, 1]
    neighbour = alpha[..., j, :] if received is None else np.asarray(received, dtype=np.float64)
    diff = alpha[..., i, :] - neighbour - graph.offsets
    if on is not None:
        diff = np.where(np.asarray(on, dtype=bool)[..., None], diff, 0.0)
    return _sum_by_receiver(diff, graph, -2)


def _sum_by_receiver(values: np.ndarray, graph: FormationGraph, axis: int) -> np.ndarray:
    """Per-edge ``values`` summed over each receiving robot's edges along ``axis`` (E → N), in
    the edges' order; 0 for a robot without edges."""
    shape = list(values.shape)
    shape[axis] = graph.n
    out = np.zeros(shape)
    if graph.num_edges == 0:
        return out
    has_edges = np.diff(graph.indptr) > 0
    # reduceat sums each robot's contiguous block of edges; robots without edges are skipped
    # because reduceat would return the next block's first element for an empty block.
    where = [slice(None)] * values.ndim
    where[axis] = has_edges
    out[tuple(where)] = np.add.reduceat(values, graph.indptr[:-1][has_edges], axis=axis)
    return out


def formation_alpha_rate(
    alpha: ArrayLike, graph: FormationGraph, k: ArrayLike, **network: ArrayLike | None
) -> np.ndarray:
    """Desired α̇ of the formation law, eq. (17): ``−k Σ_{j∈N_i} (α_i − α_j − c_ji)``.

    Args:
        alpha: ``(..., N, 2)`` [m]; k: gain [1/s], broadcastable to ``(..., N)``.
        network: ``received``, ``on`` of :func:`consensus_term`.

    Returns:
        ``(..., N, 2)`` [m/s].
    """
    k = np.asarray(k, dtype=np.float64)
    return -k[..., None] * consensus_term(alpha, graph, **network)


def marching_alpha_rate(
    alpha: ArrayLike,
    graph: FormationGraph,
    k: ArrayLike,
    leader: int,
    m: ArrayLike,
    m_dot: ArrayLike,
    *,
    feedforward: str = "corrected",
    **network: ArrayLike | None,
) -> np.ndarray:
    """Desired α̇ of the marching law (15)/(18); see the module docstring for both forms.

    Args:
        alpha: ``(..., N, 2)`` [m].
        graph: formation graph; k: gain [1/s] broadcastable to ``(..., N)``.
        leader: 0-based index of the robot that knows m(t).
        m, m_dot: ``(..., 2)`` m(t) [m] and ṁ(t) [m/s]; ``m`` is read by the leader only.
        feedforward: ``"corrected"`` (docs/conventions.md) or ``"paper"`` (eq. 15 as printed).
        network: ``received``, ``on`` of :func:`consensus_term`.

    Returns:
        ``(..., N, 2)`` [m/s].
    """
    if feedforward not in FEEDFORWARD:
        raise ValueError(f"feedforward: {feedforward!r} is not known; use one of {FEEDFORWARD}")
    alpha = np.asarray(alpha, dtype=np.float64)
    k = np.broadcast_to(np.asarray(k, dtype=np.float64), alpha.shape[:-1])
    m = np.asarray(m, dtype=np.float64)
    m_dot = np.asarray(m_dot, dtype=np.float64)
    grad = consensus_term(alpha, graph, **network)
    grad[..., leader, :] += alpha[..., leader, :] - m
    ff_gain = 1.0 if feedforward == "corrected" else -0.5 * k[..., None]
    return -k[..., None] * grad + ff_gain * m_dot[..., None, :]


@dataclass(frozen=True)
class Avoidance:
    """Parameters of inter-robot collision avoidance: the repulsive field
    (:func:`avoidance_alpha_rate`) and/or the control-barrier-function filter (:func:`cbf_filter`).

    Attributes:
        radius: detection radius R [m]: the field acts only between control points closer than R,
            and the filter constrains only pairs closer than R.
        safety: safety distance r < R [m]: the potential grows without bound as the distance → r;
            the filter keeps the distance above r.
        gain: k_a [m²/s] of the field; 0 turns the field off (allowed with the filter only).
        sensing_radius: a robot senses the α of every robot within this distance [m] (not only
            its graph neighbours); both use ``min(R, sensing_radius)``. Default: R.
        swirl: the repulsion is turned by this angle [rad] (positive counter-clockwise), which
            breaks the dead-lock of two robots on one line of approach; 0 keeps the gradient.
        max_rate: bound on the magnitude of each robot's avoidance velocity [m/s].
        filter: ``"none"`` or ``"cbf"``: minimally modify each robot's desired α̇ so that
            ``h_ij = |α_i − α_j|² − r²`` obeys ``ḣ_ij ≥ −γ h_ij`` (each robot taking half).
        cbf_rate: γ [1/s] of the filter.
    """

    radius: float
    safety: float
    gain: float
    sensing_radius: float = np.inf
    swirl: float = 0.0
    max_rate: float = 20.0
    filter: str = "none"
    cbf_rate: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 < self.safety < self.radius:
            raise ValueError(
                f"avoidance: need 0 < safety < radius, got safety {self.safety}, radius {self.radius}"
            )
        if self.filter not in FILTERS:
            raise ValueError(f"avoidance.filter: {self.filter!r} is not known; use one of {FILTERS}")
        if self.gain < 0 or (self.gain == 0 and self.filter == "none"):
            raise ValueError("avoidance.gain: must be > 0 (0 only with filter = 'cbf')")
        if not self.max_rate > 0 or not self.sensing_radius > 0 or not self.cbf_rate > 0:
            raise ValueError("avoidance: max_rate, sensing_radius and cbf_rate must be > 0")

    @property
    def reach(self) -> float:
        """The distance within which the field and the filter act, ``min(R, sensing_radius)`` [m]."""
        return min(self.radius, self.sensing_radius)


FILTERS = ("none", "cbf")


def cbf_filter(alpha: ArrayLike, rate: ArrayLike, avoidance: Avoidance) -> np.ndarray:
    """The control-barrier-function safety filter: each robot's α̇ closest to its desired one that
    keeps every sensed pair safe, ``(N, 2)`` [m/s].

    Robot i solves ``min |x − rate_i|²`` subject to ``2(α_i − α_j)·x ≥ −(γ/2)(d_ij² − r²)`` for every
    robot j within ``reach``: the barrier ``h_ij = d_ij² − r²`` then satisfies ``ḣ_ij ≥ −γ h_ij``
    when both robots of a pair do their half, so ``h ≥ 0`` is forward invariant for single
    integrators α̇ = x. Only local information: robot i's α, its desired rate and the α it senses.

    Solver: the exact solution of a 2-D quadratic program by enumerating its active sets: the
    unconstrained optimum if feasible, else the best feasible projection onto one constraint
    line, or vertex of two. Exact, with no iterations, tolerances or dependencies, and cheap for the
    few constraints a robot has (O(m³) in the m robots it senses, in the compiled kernel too).
    If no candidate is feasible (only possible once a pair is already inside r), the candidate
    with the smallest worst violation is used.
    """
    alpha = np.asarray(alpha, dtype=np.float64)
    rate = np.broadcast_to(np.asarray(rate, dtype=np.float64), alpha.shape)
    out = rate.copy()
    n = alpha.shape[-2]
    small, reach2 = avoidance.safety**2, avoidance.reach**2
    flat_alpha, flat_out = alpha.reshape(-1, n, 2), out.reshape(-1, n, 2)
    for a, o in zip(flat_alpha, flat_out, strict=True):  # any leading batch dimensions
        desired = o.copy()
        for i in range(n):
            cons = []
            for j in range(n):
                dx, dy = a[i, 0] - a[j, 0], a[i, 1] - a[j, 1]
                d2 = dx * dx + dy * dy
                if j != i and d2 < reach2:
                    cons.append((2.0 * dx, 2.0 * dy, -0.5 * avoidance.cbf_rate * (d2 - small)))
            if cons:
                o[i] = qp2(desired[i, 0], desired[i, 1], np.array(cons))
    return out


def qp2(ux: float, uy: float, cons: np.ndarray) -> tuple[float, float]:
    """``argmin |x − u|²`` s.t. ``cons[k, :2]·x ≥ cons[k, 2]``, by active-set enumeration (2-D)."""
    m = cons.shape[0]

    def worst(x: float, y: float) -> float:
        return max(cons[k, 2] - cons[k, 0] * x - cons[k, 1] * y for k in range(m))

    scale = max(1.0, float(np.abs(cons).max()))
    tol = 1e-12 * scale
    if worst(ux, uy) <= tol:
        return ux, uy
    best, best_cost = (ux, uy), np.inf
    least, least_worst = (ux, uy), np.inf
    candidates = []
    for k in range(m):
        ax, ay, c = cons[k]
        nn = ax * ax + ay * ay
        if nn > 0.0:
            t = (c - ax * ux - ay * uy) / nn
            candidates.append((ux + t * ax, uy + t * ay))
    for k in range(m):
        for q in range(k + 1, m):
            a0, a1, c0 = cons[k]
            b0, b1, c1 = cons[q]
            det = a0 * b1 - a1 * b0
            if abs(det) > 1e-12 * scale * scale:
                candidates.append(((c0 * b1 - a1 * c1) / det, (a0 * c1 - c0 * b0) / det))
    for x, y in candidates:
        w = worst(x, y)
        cost = (x - ux) ** 2 + (y - uy) ** 2
        if w <= tol and cost < best_cost:
            best, best_cost = (x, y), cost
        if w < least_worst:
            least, least_worst = (x, y), w
    return best if np.isfinite(best_cost) else least


def avoidance_alpha_rate(alpha: ArrayLike, avoidance: Avoidance) -> np.ndarray:
    """Repulsive α̇ ``(..., N, 2)`` [m/s] from every robot sensed within the detection radius.

    The avoidance function of Stipanović et al. (the authors' earlier technique),
    ``V_ij = (min(0, (d² − R²)/(d² − r²)))²`` with ``d = |α_i − α_j|``, is zero (with its gradient)
    for ``d ≥ R`` and unbounded as ``d → r``. Robot i adds ``−k_a Σ_j ∂V_ij/∂α_i``, i.e.
    ``k_a Σ_j 4 (R² − d²)(R² − r²)/(d² − r²)³ · (α_i − α_j)`` over the robots with ``d < reach``,
    turned by ``swirl`` and bounded to ``max_rate`` in magnitude. Inside the safety distance
    (``d ≤ r``) the denominator is held at ``10⁻³ (R² − r²)`` so that the push stays finite and
    points away. Row i reads only robot i's α and the α it senses. The result goes through the
    same ``A⁻¹`` decoupling as the formation term.
    """
    alpha = np.asarray(alpha, dtype=np.float64)
    big, small = avoidance.radius**2, avoidance.safety**2
    diff = alpha[..., :, None, :] - alpha[..., None, :, :]  # (..., N, N, 2): α_i − α_j
    d2 = diff[..., 0] ** 2 + diff[..., 1] ** 2
    n = alpha.shape[-2]
    near = (d2 < avoidance.reach**2) & ~np.eye(n, dtype=bool)
    den = np.maximum(d2 - small, 1e-3 * (big - small))
    coef = np.where(near, 4.0 * (big - d2) * (big - small) / den**3, 0.0)
    # Summed over j in index order, as the compiled kernel does.
    push = np.zeros(alpha.shape)
    for j in range(n):
        push += coef[..., j, None] * diff[..., j, :]
    c, s = np.cos(avoidance.swirl), np.sin(avoidance.swirl)
    turned = np.stack([c * push[..., 0] - s * push[..., 1], s * push[..., 0] + c * push[..., 1]], axis=-1)
    rate = avoidance.gain * turned
    norm = np.hypot(rate[..., 0], rate[..., 1])
    return rate * (avoidance.max_rate / np.maximum(norm, avoidance.max_rate))[..., None]


def speed_bound(l3: ArrayLike, sin_beta: ArrayLike, v_max: ArrayLike, lateral_accel: ArrayLike) -> np.ndarray:
    """The saturation-aware law's bound on |α̇| ``(..., N)`` [m/s]; 0 where there is none.

    ``l3·v_max`` (the speed of α when the car drives straight at its speed limit), and where a
    lateral acceleration bound ``a_lat`` is set the speed at which the current steering β keeps the
    front wheel's lateral acceleration ``l3·v²·|sin β|`` within it: ``l3·sqrt(a_lat / (l3·|sin β|))``.
    """
    l3 = np.asarray(l3, dtype=np.float64)
    v_max, lateral = np.asarray(v_max, dtype=np.float64), np.asarray(lateral_accel, dtype=np.float64)
    bound = np.where(np.isfinite(v_max), l3 * v_max, 0.0)
    sb = np.abs(np.asarray(sin_beta, dtype=np.float64))
    limited = np.isfinite(lateral) & (sb > 0)
    grip = l3 * np.sqrt(np.where(limited, lateral, 0.0) / (l3 * np.where(limited, sb, 1.0)))
    return np.where(limited, np.where(bound > 0, np.minimum(bound, grip), grip), bound)


FIELD_STEER_SHARE = 0.2
"""The share of the avoidance field's component across the wheel that the saturation-aware law keeps
(:func:`shaped_field`). Measured in physics over 5 perturbed starts (docs/laws.md): at 0.15
``march_crossing`` converged in 4 of 5 (median 69.6 s) and at 0.2 in 5 of 5 (54.0 s, the paper
law's 54.5 s), while ``swap_square``'s steering reverses at most 4 and 5 times per robot in 10 s
(the paper law: ~60); 0.25–0.5 cross no faster (55.7–58.4 s) and keep 5 reversals."""


BLOCKED_COMMAND = 0.2
"""A drive counts as blocked only while its command |v| exceeds this share of ``v_max``
(:func:`blocked_escape`)."""
BLOCKED_RATIO = 0.1
"""... and the car's measured v along the command stays below this share of the command (a car moving
against its command counts too, unless it is braking: ``BLOCKED_DECEL``)."""
BLOCKED_TIME = 1.0
"""[s] ... for this long. From rest the 2.38 m/s² motor reaches a tenth of a 14 m/s command in
0.6 s, so a start is not a block."""
ESCAPE_TIME = 2.0
"""[s] how long a blocked car backs off."""
ESCAPE_SPEED = 0.3
"""The speed it backs off at, a share of ``v_max``, against the direction it was blocked in."""
BLOCKED_DECEL = 0.1
"""[1/s] A car that moves against its command faster than half of ``BLOCKED_RATIO`` of it is braking,
not blocked, while its speed along the command rises by more than this share of ``v_max`` per second
(0.1: 1.4 m/s² at the tricycle's 14 m/s, where its drive brakes at 2.38 m/s²). One that another car
pushes backwards does not slow down so: it is blocked (docs/laws.md, item 8)."""


ESCAPE = (BLOCKED_COMMAND, BLOCKED_RATIO, BLOCKED_TIME, ESCAPE_TIME, ESCAPE_SPEED, BLOCKED_DECEL)
"""The escape's constants in :func:`blocked_escape`'s order (``Controller.escape``)."""


def blocked_escape(
    v: ArrayLike,
    measured: ArrayLike,
    v_max: ArrayLike,
    timer: ArrayLike,
    direction: ArrayLike,
    previous: ArrayLike,
    dt: float,
    escape: tuple[float, float, float, float, float, float] = ESCAPE,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The saturation-aware law's escape from a blocked drive (physics): ``(v, timer, direction, along)``.

    A car that commands ``|v| > BLOCKED_COMMAND·v_max`` while it moves at less than
    ``BLOCKED_RATIO`` of that command for ``BLOCKED_TIME`` is held by something: on the MuJoCo
    cars, another car's chassis (two cars that meet in a saturated transient otherwise push into
    each other for the rest of the run, ``metrics.outcome``'s ``jammed``). Moving against the
    command faster than half of ``BLOCKED_RATIO`` of it counts only while the car does not slow down
    as braking does (``BLOCKED_DECEL``): a car pushed backwards is blocked, a braking one is not. It
    then backs off for ``ESCAPE_TIME`` at ``ESCAPE_SPEED·v_max`` against the blocked direction,
    steering as the law says, and the law resumes. Uses only the car's own measured speed. In the
    ideal model the car moves at its command and is never blocked.

    Args:
        v: ``(..., N)`` the law's commanded v [1/s]; measured: the car's measured v [1/s].
        v_max: ``(..., N)`` the bound on |v| [1/s].
        timer: ``(..., N)`` [s] the time blocked so far (≥ 0), or while backing off, minus the time
            left (< 0); direction: ``(..., N)`` ±1, the sign of the command that was blocked.
        previous: ``(..., N)`` the car's speed along its command one period before [1/s] (the
            ``along`` this returned then; 0 at the start).
        dt: the control period [s].
        escape: the constants (:data:`ESCAPE`).

    Returns:
        The v to drive, the new timer and direction, and ``along``, the car's measured speed along
        the law's command [1/s] (the next call's ``previous``).
    """
    command, ratio, t_block, t_escape, s_escape, decel = escape
    v, measured = np.asarray(v, dtype=np.float64), np.asarray(measured, dtype=np.float64)
    v_max, timer = np.asarray(v_max, dtype=np.float64), np.asarray(timer, dtype=np.float64)
    direction = np.asarray(direction, dtype=np.float64)
    escaping = timer < 0.0
    along = np.where(v > 0, measured, -measured)  # the car's speed in the commanded direction
    slowing = along - np.asarray(previous, dtype=np.float64) > decel * v_max * dt
    braking = (along <= -0.5 * ratio * np.abs(v)) & slowing
    pushing = (np.abs(v) > command * v_max) & (along < ratio * np.abs(v)) & ~braking
    blocked = np.where(pushing, timer + dt, 0.0)
    starts = ~escaping & pushing & (blocked > t_block)
    new_timer = np.where(escaping, np.minimum(timer + dt, 0.0), np.where(starts, -t_escape, blocked))
    new_direction = np.where(starts, np.where(v > 0, 1.0, -1.0), direction)
    new_v = np.where(escaping, -direction * s_escape * v_max, v)
    return new_v, new_timer, new_direction, along


def shaped_field(field: ArrayLike, heading: ArrayLike, share: float) -> np.ndarray:
    """The avoidance field ``(..., N, 2)`` [m/s] with its component across the wheel scaled by ``share``.

    The saturation-aware law's shaping of the field (docs/laws.md): α moves across the wheel only
    through the steering, at ``e·u``, so a field that changes quickly with α closes a loop of gain
    ``∂field/∂α`` through the steering servo's lag, and the steering chatters between its limits (the
    paper's law reverses u ~60 times in 10 s in the square swap in physics). Along the wheel the field
    acts through the speed, with no such lag; across it only ``share`` of it is kept.

    Args:
        field: :func:`avoidance_alpha_rate`.
        heading: ``(..., N)`` the wheel's heading θ + β [rad].
        share: the kept fraction of the across-wheel component, in [0, 1].
    """
    field = np.asarray(field, dtype=np.float64)
    h = np.asarray(heading, dtype=np.float64)
    c, s = np.cos(h), np.sin(h)
    along = field[..., 0] * c + field[..., 1] * s
    across = (-field[..., 0] * s + field[..., 1] * c) * share
    return np.stack([along * c - across * s, along * s + across * c], axis=-1)


def braking_feedback(feedback: ArrayLike, terms: ArrayLike, k: float, brake_accel: ArrayLike) -> np.ndarray:
    """The feedback ``(..., N, 2)`` [m/s] no faster than a car can still brake from before its target.

    The feedback ``−k·Σ(α_i − α_j − c_ji)`` (+ the leader's ``α_n − m``) vanishes where α_i is at
    ``α_i + feedback/(k·terms)``, a distance ``D = |feedback|/(k·terms)`` away (``terms`` ``(..., N)``
    the sum's terms). A drive that brakes at ``brake_accel`` [m/s²] stops from ``√(2·brake_accel·D)``
    within D; a larger feedback is scaled down to that, its direction kept. The linear law asks for
    ``k·terms·D``, which exceeds it beyond ``D = 2·brake_accel/(k·terms)²``: so on a physical car the
    law closes in on its slot at what the drive can undo, and a car no longer overshoots its slot at
    full speed and turns back around its lock circle. ``inf`` (or robots without terms): no bound.
    The saturation-aware law applies it without an avoidance field only: beside a field, a feedback
    bounded so weakens against the field, and cars swapping places stall (docs/laws.md, item 9).
    """
    fb = np.asarray(feedback, dtype=np.float64)
    terms = np.asarray(terms, dtype=np.float64)
    brake = np.broadcast_to(np.asarray(brake_accel, dtype=np.float64), terms.shape)
    norm = np.hypot(fb[..., 0], fb[..., 1])
    on = np.isfinite(brake) & (terms > 0)
    cap = np.sqrt(2.0 * np.where(on, brake, 0.0) * norm / (k * np.where(on, terms, 1.0)))
    scale = np.where(on & (norm > cap), cap / np.where(norm > 0, norm, 1.0), 1.0)
    return fb * scale[..., None]


def capped_feedback(feedback: ArrayLike, feedforward: ArrayLike, bound: ArrayLike) -> np.ndarray:
    """``feedforward + feedback`` ``(..., N, 2)`` [m/s], the feedback's norm capped at the speed left
    beside the feedforward, ``bound − |feedforward|``; where ``bound`` is 0 there is no cap."""
    fb = np.asarray(feedback, dtype=np.float64)
    ff = np.asarray(feedforward, dtype=np.float64)
    bound = np.asarray(bound, dtype=np.float64)
    norm = np.hypot(fb[..., 0], fb[..., 1])
    cap = np.maximum(bound - np.hypot(ff[..., 0], ff[..., 1]), 0.0)
    scale = np.where((bound > 0) & (norm > cap), cap / np.where(norm > 0, norm, 1.0), 1.0)
    return ff + fb * scale[..., None]


def steer_side(steer_state: ArrayLike, limit: ArrayLike) -> np.ndarray:
    """``(..., N)``: +1 (−1) while the anti-windup state is at or beyond the upper (lower) steering
    limit, else 0."""
    state, limit = np.asarray(steer_state, dtype=np.float64), np.asarray(limit, dtype=np.float64)
    return np.where(state >= limit, 1.0, np.where(state <= -limit, -1.0, 0.0))


def aware_inputs(
    pose: ArrayLike,
    rate: ArrayLike,
    side: ArrayLike,
    l3: ArrayLike,
    e: ArrayLike,
    stall_speed: float,
    *,
    speed: ArrayLike | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """The saturation-aware allocation of a desired α̇: inputs ``(v, u)``, each ``(..., N)``.

    1. ``(v, u) = A⁻¹ α̇`` (eq. 10); with a measured ``speed``, u is the one that gives α̇'s normal
       component at the car's actual speed, ``u = (α̇·n)/e − sin β·speed``: a car whose drive
       cannot follow a speed command at once still moves α where the law wants it.
    2. Where the anti-windup state is at the steering limit (``side`` ±1) and u would push it
       further, the wheel holds (``u = 0``) and v is the least-squares speed along what the held
       wheel can do, ``g = l3·d + e·sin β·n`` (d the wheel's heading, n its normal):
       ``v = g·α̇ / |g|²``.
    3. If that v is below ``stall_speed·|α̇|/l3`` (α̇ across the held wheel: the target is inside
       the circle the car turns at its limit), the car drives on at that speed around the circle
       instead of stalling there; near the target |α̇| is small, and so is this speed.

    Args:
        pose: ``(..., N, 4)`` the fed-back pose (x, y, θ, β) [m, m, rad, rad].
        rate: ``(..., N, 2)`` desired α̇ [m/s]; side: ``(..., N)`` :func:`steer_side`.
        l3, e: per robot [m].
        stall_speed: the stall escape's speed, a fraction of the desired |α̇|.
        speed: ``(..., N)`` measured v [1/s] or ``None``.
    """
    pose = np.asarray(pose, dtype=np.float64)
    rate = np.asarray(rate, dtype=np.float64)
    l3, e = np.asarray(l3, dtype=np.float64), np.asarray(e, dtype=np.float64)
    v, u = carmodel.inputs_for_alpha_rate(pose, rate, l3, e)
    heading, sb = pose[..., 2] + pose[..., 3], np.sin(pose[..., 3])
    c, s = np.cos(heading), np.sin(heading)
    if speed is not None:
        u = (-s * rate[..., 0] + c * rate[..., 1]) / e - sb * np.asarray(speed, dtype=np.float64)
    hold = u * np.asarray(side, dtype=np.float64) > 0
    gx, gy = l3 * c - e * sb * s, l3 * s + e * sb * c
    held = (gx * rate[..., 0] + gy * rate[..., 1]) / (gx * gx + gy * gy)
    creep = stall_speed * np.hypot(rate[..., 0], rate[..., 1]) / l3
    held = np.where(np.abs(held) < creep, creep, held)
    return np.where(hold, held, v), np.where(hold, 0.0, u)


def apply_limits(
    v: ArrayLike, u: ArrayLike, v_max: ArrayLike = np.inf, u_max: ArrayLike = np.inf
) -> tuple[np.ndarray, np.ndarray]:
    """Actuator limits, applied identically by every backend.

    Each input saturates on its own, as two independent actuators would (drive speed and steering
    rate): ``|v| ≤ v_max`` [1/s] (a front-wheel speed bound s_max [m/s] is ``v_max = s_max / l3``)
    and ``|u| ≤ u_max`` [rad/s]. ``inf`` disables a limit.
    """
    v_max = np.asarray(v_max, dtype=np.float64)
    u_max = np.asarray(u_max, dtype=np.float64)
    return np.clip(v, -v_max, v_max), np.clip(u, -u_max, u_max)


def steer_state_rate(steer_state: ArrayLike, u: ArrayLike, limit: ArrayLike, ks: ArrayLike) -> np.ndarray:
    """Anti-windup steering dynamics, eq. (19): ``β̇ = u − k_s (β − sat(β))`` [rad/s]."""
    steer_state = np.asarray(steer_state, dtype=np.float64)
    return np.asarray(u, dtype=np.float64) - np.asarray(ks, dtype=np.float64) * (
        steer_state - sat(steer_state, limit)
    )


@dataclass(frozen=True, eq=False)
class Controller:
    """The decentralized law for a group of N robots, with everything it needs but the state.

    Attributes:
        graph: formation graph (offsets c_ji).
        mode: ``"formation"`` or ``"marching"``.
        k: formation/marching gain [1/s]; ks: anti-windup gain [1/s].
        leader: 0-based index of the robot that knows m(t) (marching; ignored in formation).
        l3, e: ``(N,)`` wheelbase and control-point offset [m].
        steer_limit: ``(N,)`` b* [rad], ``inf`` for none.
        v_max: ``(N,)`` bound on |v| [1/s], ``inf`` for none; u_max: ``(N,)`` bound on |u| [rad/s].
        feedforward: ``"corrected"`` | ``"paper"``; steer_feedback: ``"physical"`` | ``"internal"``.
        avoidance: the repulsive field added to every robot's desired α̇, or ``None``.
        law: ``"paper"`` | ``"saturation_aware"``; the rest is the saturation-aware law's:
        lateral_accel: ``(N,)`` the grip bound of :func:`speed_bound` [m/s²] (``inf``: none).
        brake_accel: ``(N,)`` the deceleration of :func:`braking_feedback` [m/s²] (``inf``: none).
    """

    graph: FormationGraph
    mode: str
    k: float
    ks: float
    leader: int
    l3: np.ndarray
    e: np.ndarray
    steer_limit: np.ndarray
    v_max: np.ndarray
    u_max: np.ndarray
    feedforward: str = "corrected"
    steer_feedback: str = "physical"
    avoidance: Avoidance | None = None
    law: str = "paper"
    lateral_accel: np.ndarray = np.inf
    brake_accel: np.ndarray = np.inf
    stall_speed: float = 0.2
    field_steer_share: float = FIELD_STEER_SHARE
    escape: tuple[float, float, float, float, float, float] = ESCAPE

    def __post_init__(self) -> None:
        n = self.graph.n
        if self.mode not in MODES:
            raise ValueError(f"mode: {self.mode!r} is not known; use one of {MODES}")
        if self.feedforward not in FEEDFORWARD:
            raise ValueError(f"feedforward: {self.feedforward!r} is not known; use one of {FEEDFORWARD}")
        if self.law not in LAWS:
            raise ValueError(f"law: {self.law!r} is not known; use one of {LAWS}")
        if self.steer_feedback not in STEER_FEEDBACK:
            raise ValueError(
                f"steer_feedback: {self.steer_feedback!r} is not known; use one of {STEER_FEEDBACK}"
            )
        if not 0 <= self.leader < n:
            raise ValueError(f"leader: robot {self.leader + 1} does not exist (robots are 1..{n})")
        if not 0.0 <= self.stall_speed <= 1.0:
            message = f"must be in [0, 1] (a fraction of the speed bound), got {self.stall_speed}"
            raise ValueError(f"stall_speed: {message}")
        for name in ("l3", "e", "steer_limit", "v_max", "u_max", "lateral_accel", "brake_accel"):
            arr = np.array(np.broadcast_to(np.asarray(getattr(self, name), dtype=np.float64), (n,)))
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        carmodel.inputs_for_alpha_rate(np.zeros((n, 4)), np.zeros((n, 2)), self.l3, self.e)

    @property
    def num_robots(self) -> int:
        """Number of robots N."""
        return self.graph.n

    @property
    def plain(self) -> bool:
        """The paper's law as published: no avoidance, no saturation-aware allocation."""
        return self.avoidance is None and self.law == "paper"

    def feedback_pose(self, pose: ArrayLike, steer_state: ArrayLike) -> np.ndarray:
        """The pose the law is evaluated at: the measured one, or with the anti-windup state (or
        its saturation, ``"commanded"``) as β."""
        pose = np.asarray(pose, dtype=np.float64)
        if self.steer_feedback == "physical":
            return pose
        out = pose.copy()
        state = np.asarray(steer_state, dtype=np.float64)
        out[..., 3] = state if self.steer_feedback == "internal" else sat(state, self.steer_limit)
        return out

    def alpha_rate(
        self,
        alpha: ArrayLike,
        m: ArrayLike,
        m_dot: ArrayLike,
        *,
        received: ArrayLike | None = None,
        on: ArrayLike | None = None,
        sensed: ArrayLike | None = None,
    ) -> np.ndarray:
        """Desired α̇ ``(..., N, 2)`` [m/s] for α ``(..., N, 2)`` and m, ṁ ``(..., 2)``: the
        formation or marching term plus, if configured, :func:`avoidance_alpha_rate` and
        :func:`cbf_filter`.

        Args:
            alpha, m, m_dot: each robot's own α as its law sees it, m(t), ṁ(t).
            received, on: the neighbours' α as received over each edge and the edges in use
                (:func:`consensus_term`); ``None``: the neighbours' current ``alpha``.
            sensed: ``(..., N, 2)`` the α that the avoidance senses (the robots' true α);
                ``None``: ``alpha``.
        """
        network = {"received": received, "on": on}
        if self.mode == "formation":
            rate = formation_alpha_rate(alpha, self.graph, self.k, **network)
        else:
            rate = marching_alpha_rate(
                alpha, self.graph, self.k, self.leader, m, m_dot, feedforward=self.feedforward, **network
            )
        a = self.avoidance
        if a is not None:
            true_alpha = alpha if sensed is None else sensed
            if a.gain > 0:
                rate = rate + avoidance_alpha_rate(true_alpha, a)
            if a.filter == "cbf":
                rate = cbf_filter(true_alpha, rate, a)
        return rate

    def command(
        self,
        pose: ArrayLike,
        steer_state: ArrayLike,
        m: ArrayLike,
        m_dot: ArrayLike,
        alpha: ArrayLike | None = None,
        *,
        speed: ArrayLike | None = None,
        **network: ArrayLike | None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """Limited inputs ``(v, u)``, each ``(..., N)``, from the measured state.

        Args:
            pose: ``(..., N, 4)`` measured (x, y, θ, β) with the physical wheel angle β.
            steer_state: ``(..., N)`` anti-windup steering state [rad].
            m, m_dot: ``(..., 2)`` m(t) and ṁ(t) (ignored in formation mode).
            alpha: ``(..., N, 2)`` measured control points (e.g. from a MuJoCo site); computed from
                the fed-back pose by eq. (6) when omitted.
            speed: ``(..., N)`` each car's measured v [1/s], which the saturation-aware law's
                steering corrects for (a physical car's speed lags its command); ``None``: the car
                moves at its command (the ideal model).
            network: ``received``, ``on``, ``sensed`` of :meth:`alpha_rate` (imperfect sensing
                and communication, :mod:`carform_mj.network`).
        """
        fb = self.feedback_pose(pose, steer_state)
        a = carmodel.alpha(fb, self.l3, self.e) if alpha is None else np.asarray(alpha, dtype=np.float64)
        if self.law == "saturation_aware":
            rate = self.aware_alpha_rate(a, fb, m, m_dot, **network)
            side = steer_side(steer_state, self.steer_limit)
            v, u = aware_inputs(fb, rate, side, self.l3, self.e, self.stall_speed, speed=speed)
        else:
            rate = self.alpha_rate(a, m, m_dot, **network)
            v, u = carmodel.inputs_for_alpha_rate(fb, rate, self.l3, self.e)
        return apply_limits(v, u, self.v_max, self.u_max)

    def aware_alpha_rate(
        self,
        alpha: ArrayLike,
        pose: ArrayLike,
        m: ArrayLike,
        m_dot: ArrayLike,
        *,
        received: ArrayLike | None = None,
        on: ArrayLike | None = None,
        sensed: ArrayLike | None = None,
    ) -> np.ndarray:
        """The saturation-aware law's desired α̇ ``(..., N, 2)`` [m/s].

        Without avoidance: the paper's α̇ (eq. 13 / 15, feedforward plus feedback), its feedback
        within what the car can brake (:func:`braking_feedback` of ``brake_accel``), scaled down to
        the grip part of :func:`speed_bound` of the fed-back ``pose`` (none without a
        ``lateral_accel``), its direction kept; the speed limit then clips v as in the paper's law.
        With avoidance, the bound is the whole :func:`speed_bound`: first the feedback alone is
        capped by :func:`capped_feedback` beside the whole feedforward (so that a large feedback
        cannot drown the field), the field and the filter act as in :meth:`alpha_rate`, and then
        the whole α̇ is capped by the bound (docs/laws.md, item 1).
        """
        alpha = np.asarray(alpha, dtype=np.float64)
        pose = np.asarray(pose, dtype=np.float64)
        paper = dataclasses.replace(self, avoidance=None, law="paper")
        total = paper.alpha_rate(alpha, m, m_dot, received=received, on=on)
        ff = np.zeros(alpha.shape)
        if self.mode == "marching":
            gain = 1.0 if self.feedforward == "corrected" else -0.5 * self.k
            ff = np.broadcast_to(gain * np.asarray(m_dot, dtype=np.float64)[..., None, :], alpha.shape)
        a = self.avoidance
        field = a is not None and (a.gain > 0 or a.filter == "cbf")
        if not field:  # with a field, its capped feedback (below) shapes the approach instead
            total = ff + braking_feedback(total - ff, self.feedback_terms(on), self.k, self.brake_accel)
        v_max = self.v_max if field else np.inf  # without a field only the grip bounds α̇
        bound = speed_bound(self.l3, np.sin(pose[..., 3]), v_max, self.lateral_accel)
        rate = total
        if field:
            rate = capped_feedback(total - ff, ff, bound)
        if a is not None:
            true_alpha = alpha if sensed is None else sensed
            if a.gain > 0:
                field = avoidance_alpha_rate(true_alpha, a)
                rate = rate + shaped_field(field, pose[..., 2] + pose[..., 3], self.field_steer_share)
            if a.filter == "cbf":
                rate = cbf_filter(true_alpha, rate, a)
        return capped_feedback(rate, np.zeros(rate.shape), bound)

    def feedback_terms(self, on: ArrayLike | None = None) -> np.ndarray:
        """``(..., N)`` the number of terms of each robot's feedback sum: its edges in use (``on``, as
        :func:`consensus_term`; ``None``: all), plus the leader's own term in marching."""
        g = self.graph
        if on is None:
            terms = np.diff(g.indptr).astype(np.float64)
        else:
            terms = _sum_by_receiver(np.asarray(on, dtype=np.float64), g, -1)
        if self.mode == "marching":
            terms = terms + (np.arange(g.n) == self.leader)
        return terms

    def closed_loop_rate(self, state: ArrayLike, m: ArrayLike, m_dot: ArrayLike) -> np.ndarray:
        """Right-hand side of the ideal closed loop (eq. 2 + 19) for state (x, y, θ, β_state).

        The car moves with the physical angle ``sat(β_state)``; the anti-windup state integrates
        eq. (19). Returns ``(..., N, 4)``.
        """
        state = np.asarray(state, dtype=np.float64)
        pose = state.copy()
        pose[..., 3] = sat(state[..., 3], self.steer_limit)
        v, u = self.command(pose, state[..., 3], m, m_dot)
        rate = carmodel.pose_rate(pose, v, u, self.l3)
        rate[..., 3] = steer_state_rate(state[..., 3], u, self.steer_limit, self.ks)
        return rate
