"""The edge daemon (``livemap-edge``): front end -> FIFO queue -> parallel workers -> map owner -> broadcast.

``daemon`` is the daemon (sockets and the loop), ``owner`` the map owner's logic and ``frames`` its queue and
ordering (neither has a socket), ``workers`` the stage worker processes, ``control`` the control plane's edge
side, ``stats`` the counters behind ``GET /stats`` (served by ``stats_http``), ``counters`` the stages' counters,
``notify`` sd_notify.
"""
