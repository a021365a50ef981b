"""sim_bridge: the software-in-the-loop quadrotor plant (pure math) and its process."""
