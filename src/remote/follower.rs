//! `ModelFollower`: polls a `serve-model` URL and keeps the last good model.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc::{self, Receiver};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use super::{wire, RemoteError, CONTENT_TYPE, MODEL_PATH};
use crate::classify::model::MaterialModel;
use crate::features::FeatureSpec;
use crate::volume::Volume;

/// Default whole-request timeout of one poll (connect, headers and body).
pub const DEFAULT_TIMEOUT: Duration = Duration::from_secs(2);
/// Default cap on a weights body: an 11-8-1 MLP is ~500 bytes; 1 MiB holds
/// an SVM of ~20 000 support vectors of 11 features.
pub const DEFAULT_MAX_BODY_BYTES: u64 = 1 << 20;
/// Cap on all response headers together.
const MAX_HEADER_BYTES: usize = 8 << 10;

/// Which feature specs a follower accepts.
#[derive(Debug, Clone, PartialEq)]
pub enum SpecPolicy {
    /// Any valid spec (with the expected channel count).
    Any,
    /// The first accepted model's spec; later models must use the same one.
    /// The spec's normalisation and world frame come from the training
    /// volume, so a different spec means a model trained on other data.
    PinFirst,
    /// Exactly this spec.
    Exactly(Box<FeatureSpec>),
}

#[derive(Debug, Clone)]
pub struct FollowOptions {
    /// Limit on one whole poll; a slower answer is an error (the last good
    /// model stays).
    pub timeout: Duration,
    /// Bodies over this are refused (read with this limit, never buffered
    /// beyond it).
    pub max_body_bytes: u64,
    /// Channel count of the volume the models will be applied to.
    pub channels: Option<usize>,
    pub spec: SpecPolicy,
}

impl Default for FollowOptions {
    fn default() -> FollowOptions {
        FollowOptions {
            timeout: DEFAULT_TIMEOUT,
            max_body_bytes: DEFAULT_MAX_BODY_BYTES,
            channels: None,
            spec: SpecPolicy::PinFirst,
        }
    }
}

impl FollowOptions {
    /// Options for applying models to `volume` (its channel count, spec
    /// pinned to the first model).
    pub fn for_volume(volume: &Volume) -> FollowOptions {
        FollowOptions {
            channels: Some(volume.channels()),
            ..FollowOptions::default()
        }
    }
}

/// One accepted model as received.
#[derive(Debug, Clone)]
pub struct RemoteModel {
    /// Counts accepted models of this follower: 1, 2, ...
    pub generation: u64,
    /// The server's entity tag, or (when it sent none) the hash of the body
    /// computed as `serve-model` does: identifies this version.
    pub etag: String,
    /// Size of the body it came in.
    pub body_bytes: usize,
    /// When the model file was written (its provenance), Unix seconds.
    pub created_unix_s: u64,
    pub features: FeatureSpec,
    /// Materials as in the model file, without training hyperparameters.
    pub materials: Vec<MaterialModel>,
}

/// Polls one URL. Each [`poll`](ModelFollower::poll) is one conditional GET
/// bounded by [`FollowOptions::timeout`]; call it every frame from a render
/// loop, or use [`BackgroundFollower`] to keep a UI thread free.
pub struct ModelFollower {
    agent: ureq::Agent,
    url: String,
    options: FollowOptions,
    current: Option<Arc<RemoteModel>>,
    /// Tag of a complete body that was rejected: not fetched again until
    /// the server publishes something else.
    rejected_etag: Option<String>,
    pinned: Option<FeatureSpec>,
    polls: u64,
}

impl ModelFollower {
    /// `url` is `http://host:port/model` (`http://host:port` means the
    /// same).
    pub fn new(url: &str, options: FollowOptions) -> Result<ModelFollower, RemoteError> {
        let bad = |reason: &str| RemoteError::BadUrl {
            url: url.to_string(),
            reason: reason.to_string(),
        };
        let rest = url.strip_prefix("http://").ok_or_else(|| {
            bad("only http:// is supported (use an SSH tunnel across untrusted networks)")
        })?;
        let (host, path) = match rest.find('/') {
            Some(i) => (&rest[..i], &rest[i..]),
            None => (rest, ""),
        };
        if host.is_empty() {
            return Err(bad("no host"));
        }
        let url = if path.is_empty() || path == "/" {
            format!("http://{host}{MODEL_PATH}")
        } else {
            url.to_string()
        };
        if options.max_body_bytes == 0 || options.timeout.is_zero() {
            return Err(bad("the timeout and the body limit must be above 0"));
        }
        let config = ureq::Agent::config_builder()
            .timeout_global(Some(options.timeout))
            // 304 and errors are answers to handle here, not ureq errors;
            // a weights server never redirects.
            .http_status_as_error(false)
            .max_redirects(0)
            .max_response_header_size(MAX_HEADER_BYTES)
            .user_agent(concat!("volpaint/", env!("CARGO_PKG_VERSION")))
            .accept(CONTENT_TYPE)
            .build();
        let pinned = match &options.spec {
            SpecPolicy::Exactly(spec) => Some((**spec).clone()),
            _ => None,
        };
        Ok(ModelFollower {
            agent: ureq::Agent::new_with_config(config),
            url,
            options,
            current: None,
            rejected_etag: None,
            pinned,
            polls: 0,
        })
    }

    pub fn url(&self) -> &str {
        &self.url
    }

    /// The last good model, if any arrived yet.
    pub fn current(&self) -> Option<&Arc<RemoteModel>> {
        self.current.as_ref()
    }

    /// Models accepted so far.
    pub fn generation(&self) -> u64 {
        self.current.as_ref().map_or(0, |m| m.generation)
    }

    /// Polls made so far (answered or not).
    pub fn polls(&self) -> u64 {
        self.polls
    }

    /// One conditional request. `Ok(Some(model))`: a new model was accepted
    /// and is now [`current`](ModelFollower::current); `Ok(None)`: nothing
    /// new (also when the server still offers a version refused before);
    /// `Err`: the server could not be reached in time or its answer was
    /// refused. On every error the last good model stays current.
    pub fn poll(&mut self) -> Result<Option<Arc<RemoteModel>>, RemoteError> {
        self.polls += 1;
        let mut request = self.agent.get(&self.url);
        let known = self
            .rejected_etag
            .as_ref()
            .or(self.current.as_ref().map(|m| &m.etag));
        if let Some(tag) = known {
            request = request.header("If-None-Match", tag);
        }
        let response = request.call().map_err(|e| self.transport(e))?;
        let status = response.status().as_u16();
        if status == 304 {
            return Ok(None);
        }
        if status != 200 {
            return Err(RemoteError::Status {
                url: self.url.clone(),
                status,
            });
        }
        let headers = response.headers();
        let content_type = headers
            .get("content-type")
            .and_then(|v| v.to_str().ok())
            .unwrap_or("")
            .to_string();
        let media = content_type.split(';').next().unwrap_or("").trim();
        if !media.eq_ignore_ascii_case(CONTENT_TYPE) {
            return Err(RemoteError::ContentType {
                url: self.url.clone(),
                found: content_type,
            });
        }
        let declared = headers
            .get("content-length")
            .and_then(|v| v.to_str().ok())
            .and_then(|v| v.trim().parse::<u64>().ok());
        if declared.is_some_and(|n| n > self.options.max_body_bytes) {
            return Err(self.too_large());
        }
        let server_etag = headers
            .get("etag")
            .and_then(|v| v.to_str().ok())
            .map(str::to_string);
        let body = response
            .into_body()
            .into_with_config()
            .limit(self.options.max_body_bytes)
            .read_to_vec()
            .map_err(|e| self.transport(e))?;
        // Without a tag from the server, the content identifies the version
        // (so a server without ETags does not make every poll a new model).
        let etag = server_etag.unwrap_or_else(|| wire::etag(&body));
        if self.current.as_ref().is_some_and(|m| m.etag == etag) {
            // The server went back to the model we already have.
            self.rejected_etag = None;
            return Ok(None);
        }
        if self.rejected_etag.as_ref() == Some(&etag) {
            // Refused before (a server that ignores If-None-Match).
            return Ok(None);
        }
        match self.accept(&body, etag.clone()) {
            Ok(model) => {
                self.rejected_etag = None;
                let model = Arc::new(model);
                self.current = Some(model.clone());
                Ok(Some(model))
            }
            Err(e) => {
                self.rejected_etag = Some(etag);
                Err(e)
            }
        }
    }

    fn accept(&mut self, body: &[u8], etag: String) -> Result<RemoteModel, RemoteError> {
        let decoded = wire::decode(body).map_err(|source| RemoteError::Malformed {
            url: self.url.clone(),
            source,
        })?;
        let incompatible = |reason: String| RemoteError::Incompatible {
            url: self.url.clone(),
            reason,
        };
        if let Some(channels) = self.options.channels {
            if decoded.features.channels != channels {
                return Err(incompatible(format!(
                    "the model expects {}-channel data, the volume has {channels} channel(s)",
                    decoded.features.channels
                )));
            }
        }
        match &self.pinned {
            Some(pinned) if *pinned != decoded.features => {
                return Err(incompatible(format!(
                    "its feature spec differs from the one in use ({}): trained on other data or with other inputs",
                    spec_difference(&decoded.features, pinned)
                )));
            }
            None if self.options.spec == SpecPolicy::PinFirst => {
                self.pinned = Some(decoded.features.clone());
            }
            _ => {}
        }
        Ok(RemoteModel {
            generation: self.generation() + 1,
            etag,
            body_bytes: body.len(),
            created_unix_s: decoded.created_unix_s,
            features: decoded.features,
            materials: decoded.materials,
        })
    }

    fn too_large(&self) -> RemoteError {
        RemoteError::TooLarge {
            url: self.url.clone(),
            limit: self.options.max_body_bytes,
        }
    }

    fn transport(&self, e: ureq::Error) -> RemoteError {
        let timeout = || RemoteError::Timeout {
            url: self.url.clone(),
            timeout_ms: self.options.timeout.as_millis(),
        };
        match e {
            ureq::Error::Timeout(_) => timeout(),
            ureq::Error::Io(io)
                if matches!(
                    io.kind(),
                    std::io::ErrorKind::TimedOut | std::io::ErrorKind::WouldBlock
                ) =>
            {
                timeout()
            }
            ureq::Error::BodyExceedsLimit(_) => self.too_large(),
            ureq::Error::BadUri(reason) => RemoteError::BadUrl {
                url: self.url.clone(),
                reason,
            },
            other => RemoteError::Unreachable {
                url: self.url.clone(),
                reason: other.to_string(),
            },
        }
    }
}

/// Which parts of two specs differ, for the user: "inputs, normalisation".
fn spec_difference(found: &FeatureSpec, expected: &FeatureSpec) -> String {
    let parts = [
        ("inputs", found.inputs != expected.inputs),
        ("channels", found.channels != expected.channels),
        ("intensity normalisation", found.norm != expected.norm),
        (
            "gradient scale",
            found.gradient_scale != expected.gradient_scale,
        ),
        (
            "world frame",
            found.world_offset_mm != expected.world_offset_mm
                || found.world_scale_per_mm != expected.world_scale_per_mm,
        ),
    ];
    let differ: Vec<&str> = parts.iter().filter(|p| p.1).map(|p| p.0).collect();
    format!("{} differ", differ.join(", "))
}

/// A [`ModelFollower`] polling on its own thread, for a UI loop that must
/// never wait on the network: [`try_next`](BackgroundFollower::try_next)
/// returns at once. Errors are passed on when they change (not once per
/// poll while a server stays down).
pub struct BackgroundFollower {
    events: Receiver<Result<Arc<RemoteModel>, RemoteError>>,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl BackgroundFollower {
    /// Polls every `interval` (measured from the start of each poll).
    pub fn spawn(mut follower: ModelFollower, interval: Duration) -> BackgroundFollower {
        let (send, events) = mpsc::channel();
        let stop = Arc::new(AtomicBool::new(false));
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("volpaint-follow".into())
            .spawn(move || {
                let mut last_error = String::new();
                while !flag.load(Ordering::Relaxed) {
                    let started = Instant::now();
                    let event = match follower.poll() {
                        Ok(Some(model)) => {
                            last_error.clear();
                            Some(Ok(model))
                        }
                        Ok(None) => {
                            last_error.clear();
                            None
                        }
                        Err(e) => {
                            let text = e.to_string();
                            (text != last_error).then(|| {
                                last_error = text;
                                Err(e)
                            })
                        }
                    };
                    if let Some(event) = event {
                        if send.send(event).is_err() {
                            return; // the receiver is gone
                        }
                    }
                    // Sleep in short steps so stopping is prompt.
                    while !flag.load(Ordering::Relaxed) && started.elapsed() < interval {
                        let left = interval.saturating_sub(started.elapsed());
                        std::thread::sleep(left.min(Duration::from_millis(20)));
                    }
                }
            })
            .expect("spawn the follower thread");
        BackgroundFollower {
            events,
            stop,
            thread: Some(thread),
        }
    }

    /// The next event without waiting: a new model, an error, or `None`.
    pub fn try_next(&self) -> Option<Result<Arc<RemoteModel>, RemoteError>> {
        // Empty, or disconnected (the thread only ends when dropped).
        self.events.try_recv().ok()
    }

    /// The newest model among all pending events (older ones skipped), and
    /// the errors seen since the last call.
    pub fn latest(&self) -> (Option<Arc<RemoteModel>>, Vec<RemoteError>) {
        let mut newest = None;
        let mut errors = Vec::new();
        while let Some(event) = self.try_next() {
            match event {
                Ok(m) => newest = Some(m),
                Err(e) => errors.push(e),
            }
        }
        (newest, errors)
    }
}

impl Drop for BackgroundFollower {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        // A poll in flight ends within the follower's timeout.
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
