"""``python -m rcql_sb3.collect``: see :mod:`rcql_sb3.cli.collect`."""

import sys

from rcql_sb3.cli.collect import main

if __name__ == "__main__":
    sys.exit(main())
