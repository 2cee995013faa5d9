//! End-to-end tests of the ABS workspace live under `tests/tests/`; this library is empty. The
//! coordinator-plus-workers tests join the architecture checks here as the service grows.
