"""``python -m rcql_sb3.plot``: see :mod:`rcql_sb3.cli.plot`."""

import sys

from rcql_sb3.cli.plot import main

if __name__ == "__main__":
    sys.exit(main())
