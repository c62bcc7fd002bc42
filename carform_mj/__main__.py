"""``python -m carform_mj``: the ``carform`` command line."""

import sys

from carform_mj.cli import main

if __name__ == "__main__":
    sys.exit(main())
