"""Independent checks: the exact IPOPT solution of the same OCP, and metrics in plain NumPy."""
