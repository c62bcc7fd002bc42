"""``python -m carform_mj.sweep SPEC [options]``: the same as ``carform sweep SPEC [options]``."""

import sys

from carform_mj.cli import main

if __name__ == "__main__":
    sys.exit(main(["sweep", *sys.argv[1:]]))
