"""``python -m rcql_sb3.sweep``: see :mod:`rcql_sb3.cli.sweep`."""

import sys

from rcql_sb3.cli.sweep import main

if __name__ == "__main__":
    sys.exit(main())
