"""Stage 3: from kernels to a built crate (C code, rendering, manifest, cargo build, toolchains)."""
