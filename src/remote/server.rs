//! `ModelServer`: publishes the newest valid version of a model file.
//!
//! One thread answers requests (MLP bodies are under a few KB and fit the
//! socket's buffer; larger bodies are written from a thread of their own,
//! so a slow reader stalls nobody else) and, between requests
//! and at least every [`WATCH_INTERVAL`], checks the file's length,
//! modification time and inode. A changed file is loaded and validated
//! like any model file; if that fails (a half-written file from a
//! non-atomic writer, a bad edit) the previous version stays published, the
//! failure is logged once, and the file is tried again a second later.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime};

use tiny_http::{Header, Method, Request, Response, StatusCode};

use super::{wire, RemoteError, CONTENT_TYPE, MODEL_PATH};
use crate::classify::model::ModelFile;

/// How often an idle server re-checks the model file.
pub const WATCH_INTERVAL: Duration = Duration::from_millis(200);
/// Bodies up to this size are written from the serving thread.
const INLINE_BODY_BYTES: usize = 64 << 10;
/// How long a file that failed to load waits before it is tried again
/// unchanged (a writer may still be finishing it).
const RETRY_FAILED: Duration = Duration::from_secs(1);

/// Identity of one version of the file on disk.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct FileKey {
    len: u64,
    modified: Option<SystemTime>,
    inode: u64,
}

fn file_key(path: &Path) -> std::io::Result<FileKey> {
    let meta = std::fs::metadata(path)?;
    #[cfg(unix)]
    let inode = std::os::unix::fs::MetadataExt::ino(&meta);
    #[cfg(not(unix))]
    let inode = 0;
    Ok(FileKey {
        len: meta.len(),
        modified: meta.modified().ok(),
        inode,
    })
}

/// The version being served.
struct Published {
    body: Vec<u8>,
    etag: String,
    /// 1 for the model found at start, +1 for each change of content.
    generation: u64,
}

pub struct ModelServer {
    http: Arc<tiny_http::Server>,
    addr: SocketAddr,
    path: PathBuf,
    published: Published,
    /// Key of the file version `published` came from.
    loaded: FileKey,
    /// A version that failed to load, and when.
    failed: Option<(FileKey, Instant)>,
    last_check: Instant,
    /// The file was missing or unreadable at the last check (logged once).
    unreadable: bool,
}

/// A model the weights wire format can carry: the paper's inputs only (the
/// feature bank's groups, scales and normalisation are not in version 1 of
/// the wire format).
fn load_servable(path: &Path) -> Result<ModelFile, crate::classify::model::ModelError> {
    let file = ModelFile::load(path)?;
    if file.features.bank.is_some() {
        return Err(crate::classify::model::ModelError::Unsupported(format!(
            "{}: models with feature-bank inputs cannot be served yet (the weights wire format carries the paper's inputs only); train with --features value,gradient,neighbors[,position]",
            path.display()
        )));
    }
    Ok(file)
}

impl ModelServer {
    /// Loads `model` (it must exist and be valid now) and listens on `addr`
    /// (port 0 picks a free port; see [`ModelServer::local_addr`]). Warns
    /// when `addr` is not a loopback address.
    pub fn bind(model: &Path, addr: SocketAddr) -> Result<ModelServer, RemoteError> {
        let loaded = file_key(model).map_err(|source| {
            RemoteError::Model(crate::classify::model::ModelError::Io {
                path: model.display().to_string(),
                source,
            })
        })?;
        let file = load_servable(model)?;
        let body = encode(&file);
        let published = Published {
            etag: wire::etag(&body),
            body,
            generation: 1,
        };
        let http = tiny_http::Server::http(addr).map_err(|e| RemoteError::Bind {
            addr,
            reason: e.to_string(),
        })?;
        let addr = http
            .server_addr()
            .to_ip()
            .ok_or_else(|| RemoteError::Bind {
                addr,
                reason: "not an IP listener".into(),
            })?;
        if !addr.ip().is_loopback() {
            tracing::warn!(
                "serving the model on {addr}, reachable from other machines: plain HTTP, no authentication (the server accepts no writes)"
            );
        }
        tracing::info!(
            "serving {} ({}-byte body) at http://{addr}{MODEL_PATH}",
            model.display(),
            published.body.len()
        );
        Ok(ModelServer {
            http: Arc::new(http),
            addr,
            path: model.to_path_buf(),
            published,
            loaded,
            failed: None,
            last_check: Instant::now(),
            unreadable: false,
        })
    }

    /// The address actually bound (with the chosen port).
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }

    /// The URL followers poll.
    pub fn url(&self) -> String {
        format!("http://{}{MODEL_PATH}", self.addr)
    }

    /// Generation of the published version (1 at start, +1 per change).
    pub fn generation(&self) -> u64 {
        self.published.generation
    }

    /// Size in bytes of the published body.
    pub fn body_len(&self) -> usize {
        self.published.body.len()
    }

    /// Serves until `stop` is set (checked at least every [`WATCH_INTERVAL`]).
    pub fn run(&mut self, stop: &AtomicBool) {
        while !stop.load(Ordering::Relaxed) {
            self.serve_once(WATCH_INTERVAL);
        }
    }

    /// Waits up to `wait` for one request and answers it; checks the file
    /// before answering (and when the wait ends without a request).
    pub fn serve_once(&mut self, wait: Duration) {
        match self.http.recv_timeout(wait) {
            Ok(Some(request)) => {
                self.refresh();
                self.respond(request);
            }
            Ok(None) => self.refresh(),
            Err(e) => {
                // Accept errors are transient (e.g. too many open files);
                // do not spin on them.
                tracing::warn!("model server: {e}");
                std::thread::sleep(wait);
            }
        }
        if self.last_check.elapsed() >= WATCH_INTERVAL {
            self.refresh();
        }
    }

    /// Runs the server on a thread until the handle is stopped or dropped.
    pub fn spawn(mut self) -> ServerHandle {
        let stop = Arc::new(AtomicBool::new(false));
        let http = self.http.clone();
        let addr = self.addr;
        let url = self.url();
        let flag = stop.clone();
        let thread = std::thread::Builder::new()
            .name("volpaint-serve-model".into())
            .spawn(move || self.run(&flag))
            .expect("spawn the model server thread");
        ServerHandle {
            http,
            addr,
            url,
            stop,
            thread: Some(thread),
        }
    }

    fn refresh(&mut self) {
        self.last_check = Instant::now();
        let key = match file_key(&self.path) {
            Ok(k) => {
                if self.unreadable {
                    tracing::info!("{} is back", self.path.display());
                }
                self.unreadable = false;
                k
            }
            Err(e) => {
                if !self.unreadable {
                    tracing::warn!(
                        "{}: {e}; still serving generation {}",
                        self.path.display(),
                        self.published.generation
                    );
                }
                self.unreadable = true;
                return;
            }
        };
        if key == self.loaded {
            return;
        }
        if let Some((failed, at)) = self.failed {
            if failed == key && at.elapsed() < RETRY_FAILED {
                return;
            }
        }
        match load_servable(&self.path) {
            Ok(file) => {
                self.loaded = key;
                self.failed = None;
                let body = encode(&file);
                let etag = wire::etag(&body);
                if etag != self.published.etag {
                    self.published = Published {
                        body,
                        etag,
                        generation: self.published.generation + 1,
                    };
                    tracing::info!(
                        "serving generation {} ({} bytes)",
                        self.published.generation,
                        self.published.body.len()
                    );
                }
            }
            Err(e) => {
                let first = self.failed.is_none_or(|(k, _)| k != key);
                if first {
                    tracing::warn!(
                        "not publishing the changed model file: {e}; still serving generation {}",
                        self.published.generation
                    );
                }
                self.failed = Some((key, Instant::now()));
            }
        }
    }

    fn respond(&self, request: Request) {
        let response = self.answer(&request);
        let send = move || {
            if let Err(e) = request.respond(response) {
                tracing::debug!("model server: client went away: {e}");
            }
        };
        // Small answers fit the socket's send buffer and go out at once; a
        // large (SVM) body goes out on its own thread so that a slow reader
        // cannot stall the other followers.
        if self.published.body.len() <= INLINE_BODY_BYTES {
            send();
        } else if let Err(e) = std::thread::Builder::new()
            .name("volpaint-serve-body".into())
            .spawn(send)
        {
            tracing::warn!("model server: cannot start a response thread: {e}");
        }
    }

    fn answer(&self, request: &Request) -> Response<std::io::Cursor<Vec<u8>>> {
        let text = |status: u16, message: &str| {
            Response::from_string(message)
                .with_status_code(StatusCode(status))
                .with_header(header("Content-Type", "text/plain; charset=utf-8"))
                .with_header(header("Server", "volpaint"))
        };
        if !matches!(request.method(), Method::Get | Method::Head) {
            return text(405, "volpaint serve-model is read-only: GET or HEAD only\n")
                .with_header(header("Allow", "GET, HEAD"));
        }
        let path = request.url().split('?').next().unwrap_or("");
        if path != MODEL_PATH {
            return text(404, "volpaint serve-model publishes the model at /model\n");
        }
        let etag = &self.published.etag;
        let not_modified = request
            .headers()
            .iter()
            .filter(|h| h.field.equiv("If-None-Match"))
            .any(|h| etag_matches(h.value.as_str(), etag));
        let common = |r: Response<std::io::Cursor<Vec<u8>>>| {
            r.with_header(header("Server", "volpaint"))
                .with_header(header("ETag", etag))
                // Revalidate every time: the weights change while painting.
                .with_header(header("Cache-Control", "no-cache"))
        };
        if not_modified {
            common(Response::from_data(Vec::new()).with_status_code(StatusCode(304)))
        } else {
            common(
                Response::from_data(self.published.body.clone())
                    .with_header(header("Content-Type", CONTENT_TYPE)),
            )
        }
    }
}

fn encode(file: &ModelFile) -> Vec<u8> {
    wire::encode(
        file.provenance.created_unix_s,
        &file.features,
        &file.materials,
    )
}

/// `If-None-Match` semantics (RFC 9110 13.1.2, weak comparison): a list of
/// tags or `*`.
fn etag_matches(value: &str, etag: &str) -> bool {
    value
        .split(',')
        .map(str::trim)
        .any(|t| t == "*" || t.strip_prefix("W/").unwrap_or(t) == etag)
}

fn header(name: &str, value: &str) -> Header {
    // Names and values here are ASCII constants or hex tags.
    Header::from_bytes(name.as_bytes(), value.as_bytes()).expect("ASCII header")
}

/// A server running on its own thread; stopping or dropping it closes the
/// listening socket and joins the thread.
pub struct ServerHandle {
    http: Arc<tiny_http::Server>,
    addr: SocketAddr,
    url: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ServerHandle {
    pub fn local_addr(&self) -> SocketAddr {
        self.addr
    }
    pub fn url(&self) -> &str {
        &self.url
    }
    pub fn stop(mut self) {
        self.shutdown();
    }
    fn shutdown(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        self.http.unblock();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

impl Drop for ServerHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

#[cfg(test)]
mod tests {
    use super::etag_matches;

    #[test]
    fn if_none_match_lists_weak_tags_and_star() {
        let tag = "\"00ff\"";
        assert!(etag_matches("\"00ff\"", tag));
        assert!(etag_matches("\"aa\", W/\"00ff\"", tag));
        assert!(etag_matches("*", tag));
        assert!(!etag_matches("\"00fe\"", tag));
        assert!(!etag_matches("", tag));
    }
}
