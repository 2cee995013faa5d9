//! The worker protocol of DESIGN.md (`proto/abs/v1/worker.proto`), compiled with prost and
//! tonic, and the one module ([`convert`]) that converts between its types and `abs-core`'s.

/// The generated messages, client and server of package `abs.v1`.
#[allow(missing_docs, unused_qualifications, clippy::large_enum_variant)]
pub mod v1 {
    tonic::include_proto!("abs.v1");
}

pub mod convert;
