"""The edge daemon (``livemap-edge``): front end -> FIFO queue -> parallel workers -> map owner -> broadcast.

``daemon`` is the daemon, ``workers`` the stage worker processes, ``stats`` the counters behind ``GET /stats``.
"""
