"""``python -m edge_server``: the same as ``livemap-edge``."""

import sys

from edge_server.daemon import main

if __name__ == "__main__":
    sys.exit(main())
