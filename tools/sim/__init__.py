"""The paper's network simulator (section "Network Simulator"; README.md here): the engine (``engine``), its
configuration (``config``), building and running it (``run``, ``livemap sim``), a gymnasium Env (``env``), and its
inputs: task profiles measured from the real data plane (``profile``) and the vehicles' mobility (``mobility``)."""
