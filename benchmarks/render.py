"""Rendering speed: the whole video pipeline against a bare ``Renderer.render()`` + encode, same run.

Usage::

    .venv/bin/python benchmarks/render.py [--frames N] [--full]

For each quality preset (draft, high) and size (320x240, 640x480) it times, on the paper's 250 s
scenario (Sim 2, kinematic backend) with the ``top`` camera:

* pipeline: :class:`carform_mj.render.RolloutRenderer` -- re-posing the cars at each frame's
  instant, the following camera, the overlays (trails, m(t), graph edges, desired-α ghosts), the
  readback, the text box -- piped into the H.264 encoder (``write_video``);
* bare: the same renderer's ``mujoco.Renderer`` (same world, scene flags, size) showing the same
  scene -- each frame's ``qpos`` and camera, recorded beforehand, set directly -- with only
  ``mj_kinematics`` + ``update_scene`` + ``render`` + the same encoder.

Both encode to a temporary MP4 and include the encoder's finish. Pipeline and bare runs are
interleaved, three of each, and the best of each is reported, as wall-clock and as CPU time (this
process, llvmpipe's threads included, plus the finished ffmpeg): on a shared 2-core machine the CPU
time is the steadier number. The ratio pipeline / bare is the overhead of everything this project adds (target
<= 1.3). ``--full`` also renders the whole 250 s run as the CLI would (draft, 640x480, 30 fps, 10x:
751 frames) and reports its wall time.
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
from pathlib import Path

from carform_mj import render, runner, scenario

SIZES = ((320, 240), (640, 480))


def _cpu() -> float:
    """CPU seconds of this process (llvmpipe's threads included) and of its finished children (ffmpeg)."""
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + children.ru_utime + children.ru_stime


def timed(fn) -> tuple[float, float]:
    """Wall and CPU seconds of one call of ``fn``."""
    wall, cpu = time.perf_counter(), _cpu()
    fn()
    return time.perf_counter() - wall, _cpu() - cpu


def measure(sc, rollout, quality: str, size: tuple[int, int], frames: int, out: Path, repeats: int = 3):
    with render.RolloutRenderer(sc, rollout, size=size, quality=quality, speed=10.0) as rr:
        times = rr.frame_times(30)
        step = max(1, len(times) // frames)
        chosen = [float(t) for t in times[::step][:frames]]

        def pipeline() -> None:
            rr._last_t = None  # the camera starts afresh, as in a new video
            render.write_video((rr.render(t) for t in chosen), out / "pipeline.mp4", 30, quality=quality)

        # The same scene for the baseline: each frame's qpos, camera and visible height, recorded.
        recorded = []
        rr._last_t = None
        for t in chosen:
            cam = rr._camera(rr.pose(t), t)
            recorded.append((rr.data.qpos.copy(), list(cam.lookat), rr.model.vis.global_.fovy))
        import mujoco

        cam = mujoco.MjvCamera()
        cam.type, cam.orthographic = mujoco.mjtCamera.mjCAMERA_FREE, 1
        cam.azimuth, cam.elevation, cam.distance = 90.0, -90.0, 150.0

        def bare_frames():
            for qpos, lookat, fovy in recorded:
                rr.data.qpos[:] = qpos
                mujoco.mj_kinematics(rr.model, rr.data)
                cam.lookat[:] = lookat
                rr.model.vis.global_.fovy = fovy
                rr.renderer.update_scene(rr.data, cam)
                yield rr.renderer.render()

        def bare() -> None:
            render.write_video(bare_frames(), out / "bare.mp4", 30, quality=quality)

        # Interleaved repeats, the best of each: other load on the machine hits both alike.
        runs = [(timed(pipeline), timed(bare)) for _ in range(repeats)]
    best = [min(r[k][m] for r in runs) * 1000 / len(chosen) for k in (0, 1) for m in (0, 1)]
    return best[0], best[2], best[1], best[3]  # wall pipeline, wall bare, cpu pipeline, cpu bare


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--frames", type=int, default=40, help="frames per measurement (default 40)")
    parser.add_argument(
        "--full", action="store_true", help="also render the whole 250 s run (draft, 640x480)"
    )
    args = parser.parse_args()

    backend = render.ensure_gl()
    sc = scenario.load("paper_marching_saturated")
    rollout = runner.simulate(sc)
    print(f"GL backend: {backend}; scenario {sc.name}, {sc.duration:g} s, {sc.num_robots} robots, top camera")
    print("ms/frame, best of 3 interleaved repeats; wall clock and CPU (this process + ffmpeg)")
    print(f"{'preset':<7} {'size':>8} {'pipeline wall':>14} {'bare wall':>10} {'ratio':>6}"
          f" {'pipeline CPU':>13} {'bare CPU':>9} {'ratio':>6}")  # fmt: skip
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp)
        for quality in render.QUALITIES:
            for size in SIZES:
                n = args.frames if quality == "draft" else max(8, args.frames // 4)
                pw, bw, pc, bc = measure(sc, rollout, quality, size, n, out)
                print(f"{quality:<7} {size[0]:>4}x{size[1]:<3} {pw:>14.1f} {bw:>10.1f} {pw / bw:>6.2f}"
                      f" {pc:>13.1f} {bc:>9.1f} {pc / bc:>6.2f}")  # fmt: skip
        if args.full:
            total = []
            t0 = time.perf_counter()
            files = render.render_rollout(sc, rollout, out, progress=lambda k, n: total.append(n))
            wall = time.perf_counter() - t0
            size_mb = files[0].stat().st_size / 1e6
            speed = render.default_speed(sc.duration)
            print(f"full run: {total[-1]} frames (draft 640x480, 30 fps, {speed:g}x) in {wall:.1f} s "
                  f"({1000 * wall / total[-1]:.1f} ms/frame), mp4 {size_mb:.1f} MB")  # fmt: skip


if __name__ == "__main__":
    main()
