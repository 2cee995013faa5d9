//! The worker protocol of DESIGN.md (`proto/abs/v1/worker.proto`), compiled with prost and
//! tonic, and the one module that converts between its types and `abs-core`'s.
//!
//! The protocol arrives with the experiment service; until then this crate only reserves its
//! place in the workspace layout.
