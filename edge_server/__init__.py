"""The edge daemon (``livemap-edge``): front end -> FIFO queue -> parallel workers -> map owner -> broadcast.

Not built yet: it lands with the runtime issue.
"""
