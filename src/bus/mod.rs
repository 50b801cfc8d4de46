//! The message bus: hobble's wire schema (`proto/hobble/v1`, compiled by build.rs), the zenoh key
//! expressions, the checks that turn bytes from the bus into trusted values, per-service counters,
//! and opening a zenoh session. No simulation, model or planning logic lives here.
//!
//! - [`keys`]: every key expression, in one place (ARCHITECTURE.md lists them);
//! - [`codec`]: decode + validate (schema version, dimensions, finiteness, motor indices) and the
//!   conversions between messages and hobble's own types;
//! - [`stats`]: counters, gauges and latency percentiles a service publishes as `ServiceStats`;
//! - [`access`]: user/password authentication and the role ACL;
//! - [`session`]: zenoh configuration (deploy/zenoh.json5 plus endpoint overrides) and peer checks.

pub mod access;
pub mod codec;
pub mod keys;
pub mod session;
pub mod stats;

/// Types generated from `proto/hobble/v1/*.proto` (package `hobble.v1`).
#[allow(clippy::all)]
pub mod proto {
    include!(concat!(env!("OUT_DIR"), "/hobble.v1.rs"));

    /// proto/'s FileDescriptorSet (protobuf-encoded), as MCAP's protobuf profile wants it.
    pub const FILE_DESCRIPTOR_SET: &[u8] =
        include_bytes!(concat!(env!("OUT_DIR"), "/hobble.v1.fds"));
}

/// The `Header.schema_version` this build writes and accepts.
pub const SCHEMA_VERSION: u32 = proto::SchemaVersion::Current as u32;

pub use codec::{decode, BusError, Stamper};
pub use session::BusConfig;
pub use stats::{Percentiles, ServiceStats};
