"""``python -m rcql_sb3.evaluate``: see :mod:`rcql_sb3.cli.evaluate`."""

import sys

from rcql_sb3.cli.evaluate import main

if __name__ == "__main__":
    sys.exit(main())
