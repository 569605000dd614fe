"""The vehicle daemon (``livemap-vehicle``): frame source -> stages up to y -> ship -> local map replica.

``daemon`` is the loop with its sockets; ``core`` wires the logic, which holds no socket and no clock: ``link``
(is the edge serving us), ``sync`` (the replica), ``ledger`` (one record per frame), ``control`` (x, y), ``pacing``
(the realtime rate keeper); ``local`` runs every stage into the vehicle's own map; ``receiver`` stamps deltas as
they arrive; ``notify`` talks to systemd; ``platform`` reads the hardware and the channel.
"""
