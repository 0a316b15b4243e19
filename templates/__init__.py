"""Templates of cnmpc-gen (package data): the Rust crate and the replay page."""
