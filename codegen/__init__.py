"""cnmpc-gen: code generation for fast centralized NMPC of several MAVs.

YAML problem -> validated spec -> CasADi kernels -> C -> a standalone Rust crate (PANOC +
penalty method, TCP server) -> built with cargo, served or embedded.
"""

__version__ = "0.7.0"
