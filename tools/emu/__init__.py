"""``livemap-emu``: a testbed of network namespaces on one machine, tc shaping, a delay/loss relay for kernels
without netem, and transmit-power schedules (real with ``iw``, emulated through ``livemap.channel``)."""
