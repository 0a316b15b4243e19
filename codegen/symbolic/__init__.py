"""Stage 2: the symbolic problem in CasADi (model dynamics, small SX kernels, the whole OCP)."""
