"""``python -m rcql_sb3.train``: see :mod:`rcql_sb3.cli.train`."""

import sys

from rcql_sb3.cli.train import main

if __name__ == "__main__":
    sys.exit(main())
