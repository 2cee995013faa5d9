//! The `abs` command-line binary.
fn main() {}
