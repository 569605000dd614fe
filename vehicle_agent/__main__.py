"""``python -m vehicle_agent``: the vehicle daemon (``vehicle_agent.daemon``)."""

import sys

from vehicle_agent.daemon import main

if __name__ == "__main__":
    sys.exit(main())
