"""``python -m link`` / ``teleop-link``: the relay process (see link/relay.py)."""

import sys

from link.relay import main

if __name__ == "__main__":
    sys.exit(main())
