"""``python -m p2v ...``: the same command line as ``p2v ...``."""

import sys

from p2v.cli import main

if __name__ == "__main__":
    sys.exit(main())
