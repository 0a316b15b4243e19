//! The network side: an OpEn-compatible TCP server ([`server`]), its request/response
//! protocol ([`protocol`], parsing and serialising only) and strict JSON ([`json`]). Requests
//! are executed by one [`crate::Session`] per server (docs/protocol.md).

pub mod json;
pub mod protocol;
pub mod server;
