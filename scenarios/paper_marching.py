"""Paper Sim 1: triangle formation marching on the ellipse (21), no steering saturation.

Runs ``paper_marching.toml`` beside this file::

    python scenarios/paper_marching.py [carform run options]
"""

import sys

from carform_mj.cli import run_script

if __name__ == "__main__":
    sys.exit(run_script(__file__))
