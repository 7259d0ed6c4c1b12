"""`python -m clients ...`: see clients/cli.py."""

import sys

from clients.cli import main

if __name__ == "__main__":
    sys.exit(main())
