"""Paper Sim 2: triangle formation marching on the ellipse (21), steering saturated at pi/8.

Runs ``paper_marching_saturated.toml`` beside this file::

    python scenarios/paper_marching_saturated.py [carform run options]
"""

import sys

from carform_mj.cli import run_script

if __name__ == "__main__":
    sys.exit(run_script(__file__))
