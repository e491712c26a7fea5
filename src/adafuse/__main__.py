"""`python -m adafuse ...`: the same command line as the `adafuse` script."""

import sys

from adafuse.cli import main

if __name__ == "__main__":
    sys.exit(main())
