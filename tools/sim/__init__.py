"""The paper's network simulator (section "Network Simulator") and its inputs: task profiles measured from the
real data plane (``profile``)."""
