"""Regenerate the README's picture: the paper's saturated marching (Sim 2) in MuJoCo physics.

    .venv/bin/python docs/make_readme_media.py            # writes docs/media/sim2_physics.gif and .png

Runs the shipped ``paper_marching_saturated`` scenario on the physics backend (about a minute and a
half on two cores), then renders the top-down view with trails, m(t) and the formation graph as a
looping GIF (kept under 2 MB for the repository) and a still of the last instant. Deterministic:
the same code gives the same rollout; the GIF bytes depend on Mesa's renderer only.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

from carform_mj import render, runner, scenario

OUT = Path(__file__).resolve().parent / "media"
NAME = "sim2_physics"
MAX_BYTES = 2_000_000


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=OUT, help=f"folder for the files (default {OUT})")
    parser.add_argument("--size", default="480x270", help="frame size WxH (default 480x270)")
    parser.add_argument("--speed", type=float, default=25.0, help="playback speed-up (default 25)")
    args = parser.parse_args(argv)
    sc = scenario.load("paper_marching_saturated")
    print("simulating Sim 2 in physics ...", file=sys.stderr)
    rollout = runner.simulate(sc, "physics")
    with tempfile.TemporaryDirectory() as tmp:
        paths = render.render_rollout(sc, rollout, tmp, name=NAME, size=args.size, speed=args.speed, fps=10.0,
                                      gif=True, video=False, quality="draft")  # fmt: skip
        args.out.mkdir(parents=True, exist_ok=True)
        for path in paths:
            target = args.out / path.name
            target.write_bytes(path.read_bytes())
            print(f"{target} ({target.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
    gif = args.out / f"{NAME}.gif"
    if gif.stat().st_size > MAX_BYTES:
        print(f"{gif}: {gif.stat().st_size} bytes is over the {MAX_BYTES} the README allows; use a smaller "
              "--size or a higher --speed", file=sys.stderr)  # fmt: skip
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
