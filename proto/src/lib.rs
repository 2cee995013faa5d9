//! The worker protocol of docs/service.md (`proto/abs/v1/worker.proto`), compiled with prost and
//! tonic, and the one module ([`convert`]) that converts between its types and `abs-core`'s.

/// The generated messages, client and server of package `abs.v1`.
#[allow(missing_docs, unused_qualifications, clippy::large_enum_variant)]
pub mod v1 {
    tonic::include_proto!("abs.v1");
}

pub mod convert;

/// How often a worker heartbeats the attempt in hand under a lease of `lease`: every second, or
/// every sixth of the lease when that is shorter. The coordinator checks its lease and sweep
/// settings against this period, so a healthy lease outlives an outage its sweep does not
/// notice.
pub fn heartbeat_period(lease: std::time::Duration) -> std::time::Duration {
    (lease / 6).min(std::time::Duration::from_secs(1))
}
