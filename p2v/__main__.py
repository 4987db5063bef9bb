"""``python -m p2v ...``: the same command line as ``p2v ...``."""

from p2v.cli import entry

if __name__ == "__main__":
    entry()
