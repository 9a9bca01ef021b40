//! Remote weights, after the paper: "the rendering PC queries the PC where
//! painting and neural network training occurs for the most recent set of
//! weights (under one kilobyte of data) for each frame."
//!
//! - [`ModelServer`] (`volpaint serve-model`) publishes the newest valid
//!   version of a model file over HTTP/1.1: `GET /model` (or `HEAD`) answers
//!   the compact [`wire`] body with a content-hash `ETag`; a request with a
//!   matching `If-None-Match` gets `304 Not Modified` and no body. Every
//!   other method is refused (405): the server accepts no writes. It binds to
//!   loopback unless asked otherwise.
//! - [`ModelFollower`] polls that URL with conditional requests, a timeout
//!   and a hard cap on the body, and keeps the last good model whatever the
//!   server answers; [`BackgroundFollower`] runs it on a thread for a UI.
//!
//! A viewer that wants the newest weights without ever waiting on the
//! network (names as exported here):
//!
//! ```text
//! let follower = ModelFollower::new(url, FollowOptions::for_volume(&volume))?;
//! let background = BackgroundFollower::spawn(follower, Duration::from_millis(100));
//! // each frame:
//! let (newest, errors) = background.latest();   // never blocks
//! for e in errors { status_line(e.to_string()) } // the last good model stays
//! if let Some(model) = newest { rebuild(&model.features, &model.materials) }
//! ```
//! A render loop that polls in line calls [`ModelFollower::poll`] once per
//! frame instead (bounded by [`FollowOptions::timeout`]).
//!
//! Plain HTTP without TLS or authentication: meant for loopback, an SSH
//! tunnel, or a trusted lab network (the weights are not secret, and a
//! follower validates everything it receives).

use std::net::SocketAddr;

use thiserror::Error;

mod follower;
mod server;
pub mod wire;

pub use follower::{
    BackgroundFollower, FollowOptions, ModelFollower, RemoteModel, SpecPolicy,
    DEFAULT_MAX_BODY_BYTES, DEFAULT_TIMEOUT,
};
pub use server::{ModelServer, ServerHandle, WATCH_INTERVAL};

/// Media type of a weights body.
pub const CONTENT_TYPE: &str = "application/vnd.volpaint.weights";
/// Where the server publishes the model.
pub const MODEL_PATH: &str = "/model";
/// Default port of `volpaint serve-model`.
pub const DEFAULT_PORT: u16 = 7878;

#[derive(Debug, Error)]
pub enum RemoteError {
    #[error("cannot listen on {addr}: {reason}")]
    Bind { addr: SocketAddr, reason: String },
    #[error(transparent)]
    Model(#[from] crate::classify::model::ModelError),
    #[error("'{url}' is not a usable URL: {reason}")]
    BadUrl { url: String, reason: String },
    #[error("{url}: {reason}")]
    Unreachable { url: String, reason: String },
    #[error("{url}: no complete answer within {timeout_ms} ms")]
    Timeout { url: String, timeout_ms: u128 },
    #[error("{url}: HTTP status {status} (expected 200 or 304)")]
    Status { url: String, status: u16 },
    #[error("{url}: content type '{found}', expected '{CONTENT_TYPE}' (is this a volpaint serve-model URL?)")]
    ContentType { url: String, found: String },
    #[error("{url}: response body over the {limit}-byte limit (raise FollowOptions::max_body_bytes for large SVM models)")]
    TooLarge { url: String, limit: u64 },
    #[error("{url}: malformed weights: {source}")]
    Malformed {
        url: String,
        #[source]
        source: wire::WireError,
    },
    #[error("{url}: incompatible model: {reason}")]
    Incompatible { url: String, reason: String },
}
