"""A learned-vs-analytic baseline: evolution strategies train a residual policy on the marching task.

    python examples/learn_marching.py [--minutes 22] [--out renders/learn_marching]

The policy is **residual** on the paper's law: each robot acts with ``PaperController``'s (v, u)
plus ``W·f_i``, where ``f_i`` are 10 features of robot i's own observations (its consensus error and
ṁ in its heading frame, its steering angle, how far its anti-windup state is past the wheel, its
speed, the nearest sensed robot in its heading frame, a bias), and W (2 × 10, shared by the robots)
is what is learned. ``W = 0`` is the paper's law, so training starts at the analytic baseline.

Training: OpenAI-style evolution strategies in numpy (antithetic pairs, rank-normalized returns,
Adam), on :func:`carform_mj.envs.vector_env` (one ``mujoco.batch.Batch``, 2 threads): every
generation, ``2·pairs`` environments run one 20 s episode each, a pair on the same seed. Fitness
is the episode's return minus 100 per collision. No GPU and nothing beyond numpy: the training
budget (``--minutes``, 22) plus about 5 minutes of evaluation and video on a 2-core machine.

Outputs in ``--out``: ``curve.png`` (the learning curve), ``policy.npz`` (W and the feature
scales), ``evaluation.json`` / ``evaluation.md`` (learned vs ``PaperController`` on 20 held-out
seeds, 40 s episodes: return, final and mean formation error, collisions, saturation time) and
``side_by_side.mp4`` (one held-out seed, the paper's law left, the learned policy right; skipped
with a message where no OpenGL context can be made).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from carform_mj import envs

FEATURES = 10
TRAIN_TIME = 20.0  # [s] training episodes
HELD_OUT = 100_000  # first held-out seed
SCALES = np.array([10.0, 10.0, 2.0, 2.0, 0.4, 0.4, 5.0, 10.0, 10.0, 1.0])  # feature normalization


def features(obs: dict, n: int) -> np.ndarray:
    """``(B, N, FEATURES)`` of a vector environment's observations (robot i's own only)."""
    rows = []
    for i in range(n):
        p = f"car{i}/"
        theta = obs[p + "pose"][:, 2]
        c, s = np.cos(theta), np.sin(theta)

        def local(v: np.ndarray, c=c, s=s) -> np.ndarray:  # world → robot heading frame
            return np.stack([c * v[:, 0] + s * v[:, 1], -s * v[:, 0] + c * v[:, 1]], axis=-1)

        mask = obs[p + "neighbour_mask"][..., None]
        grad = -((obs[p + "neighbour_alpha"] + obs[p + "neighbour_offset"]) * mask).sum(axis=1)
        grad += obs[p + "is_leader"] * (obs[p + "alpha"] - obs[p + "reference_position"])
        near = obs[p + "sensed_alpha"][:, 0] * obs[p + "sensed_mask"][:, :1]
        beta = obs[p + "steering_angle"][:, 0]
        rows.append(
            np.column_stack(
                [
                    local(grad),
                    local(obs[p + "reference_velocity"]),
                    beta,
                    obs[p + "steer_state"][:, 0] - beta,
                    obs[p + "speed"][:, 0],
                    local(near),
                    np.ones_like(beta),
                ]
            )
        )
    return np.stack(rows, axis=1) / SCALES


class Residual:
    """The paper's law plus ``W·f_i`` for every robot, on a vector environment."""

    def __init__(self, vec) -> None:
        self.paper = envs.PaperController(vec, clip=False)
        self.n = vec.task.num_robots
        v_max, u_max = vec.task.input_bounds
        self.scale = np.stack([v_max, u_max], axis=1)  # the residual is in units of the bounds

    def action(self, obs: dict, weights: np.ndarray) -> np.ndarray:
        """``weights`` ``(B, 2, FEATURES)`` (one policy per environment) or ``(2, FEATURES)``."""
        base = self.paper.inputs(obs)  # (B, N, 2)
        f = features(obs, self.n)
        w = np.broadcast_to(weights, (base.shape[0], 2, FEATURES))
        delta = np.einsum("bkf,bnf->bnk", w, f) * self.scale
        return (base + delta).reshape(base.shape[0], -1)


def run_episodes(
    vec, policy: Residual, weights: np.ndarray, seeds: list[int], *, record: bool = False
) -> dict:
    """One episode per environment of ``vec`` (seeded ``seeds``) under ``weights``."""
    b = vec.num_envs
    obs, _ = vec.reset(seed=seeds)
    policy.paper.reset()  # the law's escape timers start with the episodes
    done = np.zeros(b, dtype=bool)
    ret, collided = np.zeros(b), np.zeros(b, dtype=bool)
    final, errors, saturated, steps = np.zeros(b), np.zeros(b), np.zeros(b), np.zeros(b)
    limit = vec.task.index.steer_limit
    while not done.all():
        action = policy.action(obs, weights)
        obs, reward, terminated, truncated, info = vec.step(action)
        live = ~done
        ret += np.where(live, reward, 0.0)
        errors += np.where(live, info["formation_error"], 0.0)
        beta = np.stack([obs[f"car{i}/steering_angle"][:, 0] for i in range(policy.n)], axis=1)
        saturated += np.where(live, (np.abs(beta) >= 0.99 * limit).mean(axis=1), 0.0)
        steps += live
        end = (terminated | truncated) & live
        final[end], collided[end] = info["formation_error"][end], info["collided"][end]
        done |= end
    out = {
        "return": ret,
        "collided": collided,
        "final_error": final,
        "mean_error": errors / steps,
        "saturation": saturated / steps,
    }
    return out


def train(
    minutes: float, pairs: int, sigma: float, lr: float, seed: int
) -> tuple[np.ndarray, list[dict], float]:
    vec = envs.vector_env("marching", 2 * pairs, nthread=2, time_limit=TRAIN_TIME)
    policy = Residual(vec)
    rng = np.random.default_rng(seed)
    # The analytic baseline on training-length episodes (seeds of the training range), for the curve.
    baseline = run_episodes(vec, policy, np.zeros((2, FEATURES)), list(range(HELD_OUT - 2 * pairs, HELD_OUT)))
    w = np.zeros((2, FEATURES))
    m, v = np.zeros_like(w), np.zeros_like(w)
    curve = []
    start, gen = time.perf_counter(), 0
    while time.perf_counter() - start < 60.0 * minutes:
        eps = rng.standard_normal((pairs, 2, FEATURES))
        weights = np.concatenate([w + sigma * eps, w - sigma * eps])
        seeds = [int(s) for s in rng.integers(0, HELD_OUT, size=pairs)] * 2
        res = run_episodes(vec, policy, weights, seeds)
        fitness = res["return"] - 100.0 * res["collided"]
        ranks = np.empty(2 * pairs)
        ranks[np.argsort(fitness)] = np.arange(2 * pairs)
        ranks = ranks / (2 * pairs - 1) - 0.5
        grad = np.einsum("p,pkf->kf", ranks[:pairs] - ranks[pairs:], eps) / (pairs * sigma)
        gen += 1
        m = 0.9 * m + 0.1 * grad
        v = 0.999 * v + 0.001 * grad**2
        w = w + lr * (m / (1 - 0.9**gen)) / (np.sqrt(v / (1 - 0.999**gen)) + 1e-8)
        curve.append(
            {
                "generation": gen,
                "seconds": time.perf_counter() - start,
                "mean_return": float(res["return"].mean()),
                "best_return": float(res["return"].max()),
                "collisions": int(res["collided"].sum()),
                "norm_w": float(np.linalg.norm(w)),
            }
        )
        print(
            f"gen {gen:4d}  {curve[-1]['seconds']:6.0f} s  mean return {curve[-1]['mean_return']:7.1f}  "
            f"collisions {curve[-1]['collisions']}  |W| {curve[-1]['norm_w']:.3f}",
            flush=True,
        )
    vec.close()
    return w, curve, float(baseline["return"].mean())


def evaluate(w: np.ndarray, seeds: int) -> dict:
    vec = envs.vector_env("marching", seeds, nthread=2)
    policy = Residual(vec)
    held_out = [HELD_OUT + i for i in range(seeds)]
    results = {
        "paper": run_episodes(vec, policy, np.zeros_like(w), held_out),
        "learned": run_episodes(vec, policy, w, held_out),
    }
    vec.close()
    summary = {}
    for name, r in results.items():
        summary[name] = {
            "return": float(r["return"].mean()),
            "return_std": float(r["return"].std()),
            "final_error": float(r["final_error"].mean()),
            "mean_error": float(r["mean_error"].mean()),
            "collisions": int(r["collided"].sum()),
            "saturation": float(r["saturation"].mean()),
            "seeds": seeds,
        }
    wins = results["learned"]["return"] > results["paper"]["return"]
    summary["learned_better_on"] = int(wins.sum())
    return summary


def plot_curve(curve: list[dict], baseline: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gens = [c["generation"] for c in curve]
    fig, ax = plt.subplots(figsize=(7, 4))
    ax.plot(gens, [c["mean_return"] for c in curve], label="population mean (training seeds)")
    ax.axhline(baseline, color="k", ls="--", label=f"PaperController (W = 0), {TRAIN_TIME:.0f} s episodes")
    ax.set_xlabel("generation")
    ax.set_ylabel(f"return of a {TRAIN_TIME:.0f} s episode")
    ax.set_title("Residual ES on marching")
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def video(w: np.ndarray, path: Path, seconds: float = 40.0, fps: int = 10) -> str:
    """The paper's law and the learned policy on one held-out seed, side by side."""
    try:
        import imageio.v2 as imageio

        frames = []
        envs_ = [envs.load("marching", random_state=HELD_OUT) for _ in range(2)]
        steps = [e.reset() for e in envs_]
        policies = [envs.PaperController(e, clip=False) for e in envs_]
        n = envs_[0].task.num_robots
        v_max, u_max = envs_[0].task.input_bounds
        scale = np.stack([v_max, u_max], axis=1)
        every = round(1.0 / (fps * envs_[0].task.control_timestep))
        for k in range(round(seconds / envs_[0].task.control_timestep)):
            images = []
            for j, (env, pol) in enumerate(zip(envs_, policies, strict=True)):
                obs = {key: np.asarray(val)[None] for key, val in steps[j].observation.items()}
                base = pol.inputs(steps[j].observation)
                delta = (features(obs, n)[0] @ w.T) * scale if j == 1 else 0.0
                if not steps[j].last():
                    steps[j] = env.step((base + delta).ravel())
                if k % every == 0:
                    images.append(env.physics.render(height=192, width=256, camera_id="top"))
            if images:
                frames.append(np.concatenate(images, axis=1))
        imageio.mimsave(path, frames, fps=fps, macro_block_size=16)
        return f"wrote {path}"
    except Exception as err:  # no OpenGL context, or no ffmpeg: the rest of the outputs stand
        return f"no video: {type(err).__name__}: {err}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=22.0, help="training budget (wall clock)")
    parser.add_argument("--pairs", type=int, default=16, help="antithetic pairs per generation")
    parser.add_argument("--sigma", type=float, default=0.05)
    parser.add_argument("--lr", type=float, default=0.02)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--eval-seeds", type=int, default=20)
    parser.add_argument("--out", default="renders/learn_marching")
    args = parser.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()
    w, curve, baseline = train(args.minutes, args.pairs, args.sigma, args.lr, args.seed)
    np.savez(out / "policy.npz", weights=w, scales=SCALES)
    summary = evaluate(w, args.eval_seeds)
    summary["training"] = {
        "generations": len(curve),
        "minutes": curve[-1]["seconds"] / 60 if curve else 0.0,
        "pairs": args.pairs,
        "sigma": args.sigma,
        "lr": args.lr,
    }
    plot_curve(curve, baseline, out / "curve.png")
    summary["training"]["paper_return_20s"] = baseline
    (out / "curve.json").write_text(json.dumps(curve))
    summary["video"] = video(w, out / "side_by_side.mp4")
    summary["total_minutes"] = (time.perf_counter() - start) / 60
    (out / "evaluation.json").write_text(json.dumps(summary, indent=1))
    rows = [
        "| policy | return (mean ± sd) | final error | mean error | collisions | saturation time |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("paper", "learned"):
        s = summary[name]
        rows.append(
            f"| {name} | {s['return']:.1f} ± {s['return_std']:.1f} | {s['final_error']:.3f} m "
            f"| {s['mean_error']:.3f} m | {s['collisions']} / {s['seeds']} | {s['saturation']:.1%} |"
        )
    table = "\n".join(rows)
    (out / "evaluation.md").write_text(table + "\n")
    print(table)
    print(
        f"learned better on {summary['learned_better_on']} of {args.eval_seeds} seeds; {summary['video']}; "
        f"{summary['total_minutes']:.1f} min in all"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
