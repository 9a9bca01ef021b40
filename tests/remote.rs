//! Remote weights over loopback: `ModelServer` publishing a model file,
//! `ModelFollower` polling it (bytes per poll measured through a counting
//! proxy), hostile answers from a fake server, the read-only HTTP surface,
//! and `render --follow` writing one frame per model generation.

mod gpu_support;

use std::io::{BufRead, BufReader, Read, Write};
use std::net::{Shutdown, SocketAddr, TcpListener, TcpStream};
use std::path::Path;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use volpaint::classify::mlp::{Mlp, MlpParams};
use volpaint::classify::model::{AnyClassifier, MaterialModel, ModelFile, SourceInfo};
use volpaint::features::{FeatureSpec, Inputs};
use volpaint::remote::{
    wire, BackgroundFollower, FollowOptions, ModelFollower, ModelServer, RemoteError, ServerHandle,
    SpecPolicy, CONTENT_TYPE,
};
use volpaint::volume::Volume;

/// A small scalar volume: a bright ball in a dark box.
fn volume(n: usize) -> Volume {
    let c = (n as f32 - 1.0) / 2.0;
    let values = (0..n * n * n)
        .map(|i| {
            let (x, y, z) = (i % n, (i / n) % n, i / (n * n));
            let r2 = [x, y, z]
                .map(|v| (v as f32 - c).powi(2))
                .iter()
                .sum::<f32>();
            if r2 < (0.3 * n as f32).powi(2) {
                200.0
            } else {
                20.0 + (i % 7) as f32
            }
        })
        .collect();
    Volume::from_f32([n; 3], [1.0; 3], values).expect("volume")
}

/// An 11-8-1 MLP (the paper's size) with weights drawn from `seed`.
fn mlp(seed: u64) -> AnyClassifier {
    let params = MlpParams {
        hidden: 8,
        seed,
        ..MlpParams::default()
    };
    AnyClassifier::Mlp(Mlp::new(11, params).expect("mlp"))
}

fn model_file(volume: &Volume, classifier: AnyClassifier) -> ModelFile {
    let spec = FeatureSpec::for_volume(volume, Inputs::all(1)).expect("spec");
    assert_eq!(spec.len(), 11);
    let material = MaterialModel {
        name: "brain".into(),
        label: 2,
        colour: [1.0, 0.4, 0.7],
        classifier,
        samples_in: 100,
        samples_out: 200,
        training_seconds: 0.25,
    };
    ModelFile::new(spec, vec![material], SourceInfo::of(volume, None))
}

fn weights(c: &AnyClassifier) -> Vec<f32> {
    match c {
        AnyClassifier::Mlp(m) => m.parameters().to_vec(),
        AnyClassifier::Svm(_) => panic!("an MLP was sent"),
    }
}

fn serve(path: &Path) -> ServerHandle {
    ModelServer::bind(path, "127.0.0.1:0".parse().expect("addr"))
        .expect("bind")
        .spawn()
}

fn options() -> FollowOptions {
    FollowOptions {
        channels: Some(1),
        timeout: Duration::from_millis(500),
        ..FollowOptions::default()
    }
}

/// A TCP proxy counting bytes each way (request bytes up, response bytes
/// down), so the test measures what the follower really exchanges.
struct CountingProxy {
    addr: SocketAddr,
    up: Arc<AtomicU64>,
    down: Arc<AtomicU64>,
}

impl CountingProxy {
    fn start(upstream: SocketAddr) -> CountingProxy {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind proxy");
        let addr = listener.local_addr().expect("proxy addr");
        let up = Arc::new(AtomicU64::new(0));
        let down = Arc::new(AtomicU64::new(0));
        let (u, d) = (up.clone(), down.clone());
        std::thread::spawn(move || {
            for client in listener.incoming().flatten() {
                let Ok(server) = TcpStream::connect(upstream) else {
                    continue;
                };
                let pipe = |mut from: TcpStream, mut to: TcpStream, count: Arc<AtomicU64>| {
                    std::thread::spawn(move || {
                        let mut buf = [0u8; 4096];
                        while let Ok(n) = from.read(&mut buf) {
                            if n == 0 {
                                break;
                            }
                            count.fetch_add(n as u64, Ordering::SeqCst);
                            if to.write_all(&buf[..n]).is_err() {
                                break;
                            }
                        }
                        let _ = to.shutdown(Shutdown::Write);
                    });
                };
                let (c2, s2) = (
                    client.try_clone().expect("clone"),
                    server.try_clone().expect("clone"),
                );
                pipe(client, server, u.clone());
                pipe(s2, c2, d.clone());
            }
        });
        CountingProxy { addr, up, down }
    }

    fn total(&self) -> u64 {
        self.up.load(Ordering::SeqCst) + self.down.load(Ordering::SeqCst)
    }
}

/// Polls until a new model arrives (the server sees a rewrite at the next
/// request, so this is normally the first poll).
fn poll_until_new(f: &mut ModelFollower) -> Arc<volpaint::remote::RemoteModel> {
    let deadline = Instant::now() + Duration::from_secs(10);
    loop {
        if let Some(m) = f.poll().expect("poll") {
            return m;
        }
        assert!(Instant::now() < deadline, "no new model within 10 s");
        std::thread::sleep(Duration::from_millis(20));
    }
}

#[test]
fn follower_sees_each_new_model_and_every_poll_stays_under_1_kb() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let vol = volume(8);
    let first = model_file(&vol, mlp(1));
    first.save(&path).expect("save");
    let server = serve(&path);
    let proxy = CountingProxy::start(server.local_addr());
    let mut follower =
        ModelFollower::new(&format!("http://{}", proxy.addr), options()).expect("follower");

    let before = proxy.total();
    let m1 = follower.poll().expect("poll").expect("first model");
    let first_poll = proxy.total() - before; // includes nothing but HTTP bytes
    assert_eq!(m1.generation, 1);
    assert_eq!(
        weights(&m1.materials[0].classifier),
        weights(&first.materials[0].classifier)
    );
    assert_eq!(m1.features, first.features);
    assert_eq!(m1.materials[0].name, "brain");

    // Unchanged: conditional request, 304, no body.
    let before = proxy.total();
    const N: u64 = 20;
    let started = Instant::now();
    for _ in 0..N {
        assert!(follower.poll().expect("poll").is_none());
    }
    let poll_ms = started.elapsed().as_secs_f64() * 1e3 / N as f64;
    let unchanged = (proxy.total() - before) as f64 / N as f64;

    // The same content saved again keeps its ETag: still 304.
    first.save(&path).expect("save again");
    assert!(follower.poll().expect("poll").is_none());

    // Changed weights: the next poll brings them.
    let second = model_file(&vol, mlp(2));
    second.save(&path).expect("save");
    let before = proxy.total();
    let m2 = poll_until_new(&mut follower);
    let changed = proxy.total() - before;
    assert_eq!(m2.generation, 2);
    assert_eq!(
        weights(&m2.materials[0].classifier),
        weights(&second.materials[0].classifier)
    );
    assert_ne!(
        weights(&m1.materials[0].classifier),
        weights(&m2.materials[0].classifier)
    );
    assert_eq!(follower.generation(), 2);

    eprintln!(
        "bytes per poll (HTTP request + response, 11-8-1 MLP, body {} bytes): first {first_poll}, unchanged (304) {unchanged:.0}, changed {changed}; model file {} bytes; {poll_ms:.2} ms per 304 poll through the proxy",
        m2.body_bytes,
        std::fs::metadata(&path).expect("stat").len()
    );
    assert!(unchanged < 400.0, "304 poll {unchanged} bytes");
    assert!(changed < 1024, "changed poll {changed} bytes");
    assert!(first_poll < 1024, "first poll {first_poll} bytes");
    server.stop();
}

#[test]
fn an_invalid_or_missing_file_never_replaces_the_last_good_model() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let vol = volume(8);
    let good = model_file(&vol, mlp(1));
    good.save(&path).expect("save");
    let server = serve(&path);
    let mut follower = ModelFollower::new(server.url(), options()).expect("follower");
    let m1 = follower.poll().expect("poll").expect("first model");

    // A half-written file (a non-atomic writer caught mid-way).
    let json = good.to_json();
    std::fs::write(&path, &json[..json.len() / 2]).expect("write");
    for _ in 0..3 {
        assert!(follower.poll().expect("poll").is_none());
    }
    // A valid JSON document that is not a valid model (classifier with the
    // wrong number of inputs).
    let mut bad = model_file(&vol, mlp(3));
    bad.materials[0].classifier = AnyClassifier::Mlp(
        Mlp::new(
            5,
            MlpParams {
                seed: 3,
                ..MlpParams::default()
            },
        )
        .expect("mlp"),
    );
    std::fs::write(&path, bad.to_json()).expect("write");
    assert!(follower.poll().expect("poll").is_none());
    // The file disappears.
    std::fs::remove_file(&path).expect("remove");
    assert!(follower.poll().expect("poll").is_none());
    assert_eq!(follower.current().expect("kept").etag, m1.etag);

    // A good file again: served at once.
    let next = model_file(&vol, mlp(4));
    next.save(&path).expect("save");
    let m2 = poll_until_new(&mut follower);
    assert_eq!(
        weights(&m2.materials[0].classifier),
        weights(&next.materials[0].classifier)
    );
    server.stop();
}

/// One scripted answer of the fake server.
#[derive(Clone)]
enum Answer {
    /// Status, content type, body; `Connection: close` after it.
    Full(u16, &'static str, Vec<u8>),
    /// A good answer without an ETag.
    Untagged(Vec<u8>),
    /// A Content-Length far over the follower's cap, no body sent.
    Announces(u64),
    /// Chunked without a length, more bytes than the cap.
    Endless(usize),
    /// Headers, then the body only after `Duration`.
    Slow(Vec<u8>, Duration),
}

/// A fake weights server answering the n-th connection with `script[n]`
/// (each on its own thread, so a slow answer does not delay the next one),
/// recording each request's header block.
struct FakeServer {
    addr: SocketAddr,
    requests: Arc<Mutex<Vec<String>>>,
}

impl FakeServer {
    fn start(script: Vec<Answer>) -> FakeServer {
        let listener = TcpListener::bind("127.0.0.1:0").expect("bind fake");
        let addr = listener.local_addr().expect("addr");
        let requests = Arc::new(Mutex::new(Vec::new()));
        let log = requests.clone();
        let next = Arc::new(AtomicUsize::new(0));
        std::thread::spawn(move || {
            for stream in listener.incoming().flatten() {
                let i = next.fetch_add(1, Ordering::SeqCst);
                let Some(answer) = script.get(i).cloned() else {
                    return;
                };
                let log = log.clone();
                std::thread::spawn(move || answer_one(stream, i, answer, &log));
            }
        });
        FakeServer { addr, requests }
    }

    fn url(&self) -> String {
        format!("http://{}/model", self.addr)
    }
}

/// Answers one request; the ETag of the i-th answer is `"fake{i}"`.
fn answer_one(mut stream: TcpStream, i: usize, answer: Answer, log: &Mutex<Vec<String>>) {
    let mut reader = BufReader::new(stream.try_clone().expect("clone"));
    let mut head = String::new();
    loop {
        let mut line = String::new();
        if reader.read_line(&mut line).unwrap_or(0) == 0 || line == "\r\n" {
            break;
        }
        head.push_str(&line);
    }
    log.lock().expect("log").push(head);
    let headers = |status: u16, ct: &str, extra: &str| {
        format!("HTTP/1.1 {status} X\r\nContent-Type: {ct}\r\nConnection: close\r\n{extra}\r\n")
    };
    // Write errors: the follower may have given up already (that is the point).
    let _ = match answer {
        Answer::Full(status, ct, body) => stream
            .write_all(
                headers(
                    status,
                    ct,
                    &format!("Content-Length: {}\r\nETag: \"fake{i}\"\r\n", body.len()),
                )
                .as_bytes(),
            )
            .and_then(|_| stream.write_all(&body)),
        Answer::Untagged(body) => stream
            .write_all(
                headers(
                    200,
                    CONTENT_TYPE,
                    &format!("Content-Length: {}\r\n", body.len()),
                )
                .as_bytes(),
            )
            .and_then(|_| stream.write_all(&body)),
        Answer::Announces(n) => stream
            .write_all(headers(200, CONTENT_TYPE, &format!("Content-Length: {n}\r\n")).as_bytes()),
        Answer::Endless(n) => {
            let chunk = vec![b'x'; 4096];
            let mut r = stream
                .write_all(headers(200, CONTENT_TYPE, "Transfer-Encoding: chunked\r\n").as_bytes());
            let mut sent = 0;
            while r.is_ok() && sent < n {
                r = stream
                    .write_all(b"1000\r\n")
                    .and_then(|_| stream.write_all(&chunk))
                    .and_then(|_| stream.write_all(b"\r\n"));
                sent += chunk.len();
            }
            r
        }
        Answer::Slow(body, delay) => stream
            .write_all(
                headers(
                    200,
                    CONTENT_TYPE,
                    &format!("Content-Length: {}\r\n", body.len()),
                )
                .as_bytes(),
            )
            .and_then(|_| {
                std::thread::sleep(delay);
                stream.write_all(&body)
            }),
    };
}

#[test]
fn hostile_answers_are_rejected_and_the_last_good_model_kept() {
    let vol = volume(8);
    let good = model_file(&vol, mlp(1));
    let encode = |m: &ModelFile| wire::encode(0, &m.features, &m.materials);
    let good_body = encode(&good);
    // Same weights, spec from a volume with other intensities.
    let mut other_spec = model_file(&volume(8), mlp(2));
    other_spec.features.norm[0].offset += 50.0;
    // A three-channel spec (RGB) against a one-channel volume.
    let mut rgb_spec = other_spec.features.clone();
    rgb_spec.channels = 3;
    rgb_spec.inputs.gradient = false;
    rgb_spec.norm = vec![rgb_spec.norm[0]; 3];
    let rgb = MaterialModel {
        classifier: AnyClassifier::Mlp(Mlp::new(24, MlpParams::default()).expect("24-input mlp")),
        ..good.materials[0].clone()
    };
    let mut truncated = good_body.clone();
    truncated.truncate(good_body.len() - 10);
    let mut nan = good_body.clone();
    let at = nan.len() - 4;
    nan[at..].copy_from_slice(&f32::NAN.to_le_bytes());
    // Far beyond the follower's 400 ms timeout, and beyond the 2 s bound
    // below, so a poll that waited for it would fail both checks.
    let slow = Duration::from_secs(3);
    let script = vec![
        Answer::Full(200, CONTENT_TYPE, good_body.clone()),
        Answer::Full(200, CONTENT_TYPE, b"<html>not weights</html>".to_vec()),
        Answer::Full(200, CONTENT_TYPE, truncated),
        Answer::Full(200, CONTENT_TYPE, nan),
        Answer::Full(200, "text/html", good_body.clone()),
        Answer::Announces(64 << 20),
        Answer::Endless(2 << 20),
        Answer::Slow(good_body.clone(), slow),
        Answer::Full(200, CONTENT_TYPE, encode(&other_spec)),
        Answer::Full(200, CONTENT_TYPE, wire::encode(0, &rgb_spec, &[rgb])),
        Answer::Full(500, "text/plain", b"oops".to_vec()),
        Answer::Full(200, CONTENT_TYPE, encode(&model_file(&vol, mlp(5)))),
        Answer::Untagged(encode(&model_file(&vol, mlp(6)))),
        Answer::Untagged(encode(&model_file(&vol, mlp(6)))),
        Answer::Untagged(b"VPWT junk".to_vec()),
        Answer::Untagged(b"VPWT junk".to_vec()),
    ];
    let fake = FakeServer::start(script);
    let mut follower = ModelFollower::new(
        &fake.url(),
        FollowOptions {
            timeout: Duration::from_millis(400),
            max_body_bytes: 64 << 10,
            channels: Some(1),
            spec: SpecPolicy::PinFirst,
        },
    )
    .expect("follower");
    let m1 = follower.poll().expect("poll").expect("good model");
    let kept = weights(&m1.materials[0].classifier);

    let mut expect = |what: &str, check: fn(&RemoteError) -> bool| {
        let started = Instant::now();
        let e = follower.poll().expect_err(what);
        eprintln!("{what}: {e}");
        assert!(check(&e), "{what}: unexpected error {e:?}");
        assert!(
            // Generous for a loaded CI machine; the timeout itself is 400 ms.
            started.elapsed() < Duration::from_secs(2),
            "{what} took {:?}",
            started.elapsed()
        );
        let current = follower.current().expect("last good model kept");
        assert_eq!(current.generation, 1, "{what}");
        assert_eq!(weights(&current.materials[0].classifier), kept, "{what}");
    };
    expect("garbage", |e| matches!(e, RemoteError::Malformed { .. }));
    expect("truncated", |e| matches!(e, RemoteError::Malformed { .. }));
    expect("NaN weight", |e| matches!(e, RemoteError::Malformed { .. }));
    expect("wrong content type", |e| {
        matches!(e, RemoteError::ContentType { .. })
    });
    expect("announced 64 MiB", |e| {
        matches!(e, RemoteError::TooLarge { .. })
    });
    expect("endless chunked", |e| {
        matches!(e, RemoteError::TooLarge { .. })
    });
    expect("slow body", |e| matches!(e, RemoteError::Timeout { .. }));
    expect("other spec", |e| {
        matches!(e, RemoteError::Incompatible { .. })
    });
    expect("three channels", |e| {
        matches!(e, RemoteError::Incompatible { .. })
    });
    expect("server error", |e| {
        matches!(e, RemoteError::Status { status: 500, .. })
    });
    let m2 = follower.poll().expect("poll").expect("a good model again");
    assert_eq!(m2.generation, 2);
    // Without ETags the content identifies the version: the same body
    // twice is one generation.
    assert_eq!(
        follower.poll().expect("poll").expect("untagged").generation,
        3
    );
    assert!(follower.poll().expect("poll").is_none());
    // A refused untagged body is refused once, then is "nothing new".
    assert!(matches!(
        follower.poll(),
        Err(RemoteError::Malformed { .. })
    ));
    assert!(follower.poll().expect("poll").is_none());
    assert_eq!(follower.generation(), 3);

    let requests: Vec<String> = fake
        .requests
        .lock()
        .expect("log")
        .iter()
        .map(|r| r.to_ascii_lowercase())
        .collect();
    assert!(!requests[0].contains("if-none-match"));
    // After the good model, the follower asks conditionally; after a
    // complete body it refused, it names that body's tag (not re-fetched).
    assert!(
        requests[1].contains("if-none-match: \"fake0\""),
        "{}",
        requests[1]
    );
    assert!(
        requests[2].contains("if-none-match: \"fake1\""),
        "{}",
        requests[2]
    );
}

/// Sends a raw request, returns the whole answer (`Connection: close`).
fn raw(addr: SocketAddr, request: &str) -> String {
    let mut s = TcpStream::connect(addr).expect("connect");
    s.set_read_timeout(Some(Duration::from_secs(5)))
        .expect("timeout");
    s.write_all(request.as_bytes()).expect("send");
    let mut out = Vec::new();
    let _ = s.read_to_end(&mut out);
    String::from_utf8_lossy(&out).into_owned()
}

#[test]
fn the_server_is_read_only_and_loopback_by_default() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    model_file(&volume(8), mlp(1)).save(&path).expect("save");
    let before = std::fs::read(&path).expect("read");
    let server = serve(&path);
    let addr = server.local_addr();
    assert!(addr.ip().is_loopback());
    for method in ["POST", "PUT", "DELETE", "PATCH"] {
        let answer = raw(
            addr,
            &format!("{method} /model HTTP/1.1\r\nHost: x\r\nContent-Length: 5\r\nConnection: close\r\n\r\nhello"),
        );
        assert!(answer.starts_with("HTTP/1.1 405"), "{method}: {answer}");
        assert!(answer.contains("Allow: GET, HEAD"), "{method}: {answer}");
    }
    assert_eq!(std::fs::read(&path).expect("read"), before, "file changed");
    let answer = raw(
        addr,
        "GET /other HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    );
    assert!(answer.starts_with("HTTP/1.1 404"), "{answer}");
    let head = raw(
        addr,
        "HEAD /model HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    );
    assert!(head.starts_with("HTTP/1.1 200"), "{head}");
    assert!(
        head.contains(CONTENT_TYPE) && head.contains("ETag: \""),
        "{head}"
    );
    assert!(head.ends_with("\r\n\r\n"), "HEAD sent a body: {head:?}");
    let get = raw(
        addr,
        "GET /model HTTP/1.1\r\nHost: x\r\nConnection: close\r\n\r\n",
    );
    let (headers, _) = get.split_once("\r\n\r\n").expect("header block");
    let etag = headers
        .lines()
        .find_map(|l| l.strip_prefix("ETag: "))
        .expect("ETag");
    let not_modified = raw(
        addr,
        &format!(
            "GET /model HTTP/1.1\r\nHost: x\r\nIf-None-Match: {etag}\r\nConnection: close\r\n\r\n"
        ),
    );
    assert!(not_modified.starts_with("HTTP/1.1 304"), "{not_modified}");
    assert!(not_modified.ends_with("\r\n\r\n"), "304 with a body");
    eprintln!("304 answer: {} bytes", not_modified.len());
    server.stop();
}

#[test]
fn a_background_follower_never_blocks_and_delivers_new_models() {
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let vol = volume(8);
    model_file(&vol, mlp(1)).save(&path).expect("save");
    let server = serve(&path);
    let follower = ModelFollower::new(server.url(), options()).expect("follower");
    let background = BackgroundFollower::spawn(follower, Duration::from_millis(20));
    let wait_for = |generation: u64| {
        let deadline = Instant::now() + Duration::from_secs(10);
        loop {
            let t = Instant::now();
            let (newest, errors) = background.latest();
            // A poll takes up to the 500 ms timeout; latest() must not wait for it.
            assert!(t.elapsed() < Duration::from_millis(200), "latest() blocked");
            assert!(errors.is_empty(), "{errors:?}");
            if let Some(m) = newest {
                return m;
            }
            assert!(
                Instant::now() < deadline,
                "generation {generation} never came"
            );
            std::thread::sleep(Duration::from_millis(10));
        }
    };
    assert_eq!(wait_for(1).generation, 1);
    let next = model_file(&vol, mlp(7));
    next.save(&path).expect("save");
    let m = wait_for(2);
    assert_eq!(m.generation, 2);
    assert_eq!(
        weights(&m.materials[0].classifier),
        weights(&next.materials[0].classifier)
    );
    drop(background);
    server.stop();
}

/// Weights followed over loopback drive the POST ray caster (lavapipe,
/// validation on): each generation renders, and the frames differ.
#[test]
fn followed_weights_render_on_the_gpu() {
    use volpaint::gpu::{Material, OrbitCamera, RayCaster, RenderSettings, WeightSource};
    let ctx = gpu_support::context();
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let vol = volume(16);
    model_file(&vol, mlp(1)).save(&path).expect("save");
    let server = serve(&path);
    let mut follower = ModelFollower::new(
        server.url(),
        FollowOptions {
            timeout: Duration::from_secs(2),
            ..FollowOptions::for_volume(&vol)
        },
    )
    .expect("follower");
    let mut caster = RayCaster::new(&ctx).expect("ray caster");
    caster.upload_volume(&vol).expect("upload");
    let settings = RenderSettings {
        width: 24,
        height: 24,
        camera: OrbitCamera::new(30.0, 20.0, 3.0),
        ..RenderSettings::default()
    };
    let material = Material {
        // Every certainty above 0 shows, so any change of weights does.
        ramp_lo: 0.0,
        ramp_hi: 1.0,
        max_opacity: 0.5,
        ..Material::new([1.0, 0.6, 0.3])
    };
    let mut frames = Vec::new();
    for seed in [1, 2] {
        if seed != 1 {
            model_file(&vol, mlp(seed)).save(&path).expect("save");
        }
        let m = poll_until_new(&mut follower);
        let frame = caster
            .render_post(
                &[&m.materials[0].classifier],
                &m.features,
                &[material],
                &settings,
                WeightSource::Auto,
            )
            .expect("render");
        frames.push(frame.straight_rgba());
    }
    assert_ne!(frames[0], frames[1], "new weights, same frame");
    drop(caster);
    gpu_support::assert_no_validation_messages(ctx.validation_log());
    server.stop();
}

/// `volpaint render --follow` (PRE, the resident classifier path) writes one
/// PNG per model generation while the model file is rewritten.
#[test]
fn render_follow_writes_a_frame_per_model_generation() {
    gpu_support::init(); // pins lavapipe for the child process
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    let vol = volume(16);
    let volume_path = dir.path().join("ball.nii.gz");
    volpaint::volume::nifti::write(&volume_path, &vol).expect("write volume");
    model_file(&vol, mlp(1)).save(&path).expect("save");
    let server = serve(&path);
    let frames = dir.path().join("frames");
    let child = std::process::Command::new(env!("CARGO_BIN_EXE_volpaint"))
        .args(["render", "--volume"])
        .arg(&volume_path)
        .args(["--follow", server.url(), "--mode", "pre", "--size", "24x24"])
        .args(["--ramp", "0,1", "--poll-ms", "30", "--until-idle", "3"])
        .arg("--out-dir")
        .arg(&frames)
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        .spawn()
        .expect("run volpaint");
    let wait_for = |name: &str| {
        let deadline = Instant::now() + Duration::from_secs(20);
        while !frames.join(name).is_file() {
            assert!(Instant::now() < deadline, "{name} never written");
            std::thread::sleep(Duration::from_millis(20));
        }
    };
    wait_for("frame-00001.png");
    let saved = Instant::now();
    model_file(&vol, mlp(2)).save(&path).expect("save");
    wait_for("frame-00002.png");
    eprintln!(
        "render --follow (PRE, 16³ → 24², lavapipe, --poll-ms 30): model saved → new frame on disk in {:.0} ms",
        saved.elapsed().as_secs_f64() * 1e3
    );
    // A broken file in between is not a generation.
    std::fs::write(&path, b"{ not a model").expect("write");
    std::thread::sleep(Duration::from_millis(200));
    model_file(&vol, mlp(3)).save(&path).expect("save");
    wait_for("frame-00003.png");
    let out = child.wait_with_output().expect("wait");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "render --follow failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let mut names: Vec<String> = std::fs::read_dir(&frames)
        .expect("frames")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    assert_eq!(
        names,
        ["frame-00001.png", "frame-00002.png", "frame-00003.png"]
    );
    assert!(stdout.contains("3 frame(s) written"), "{stdout}");
    let png = |n: &str| {
        image::open(frames.join(n))
            .expect("png")
            .to_rgba8()
            .into_raw()
    };
    assert_ne!(png("frame-00001.png"), png("frame-00002.png"));
    server.stop();
}

/// `volpaint serve-model`: loopback by default, prints its URL (port 0 picks
/// one), serves what a follower accepts; `--bind` elsewhere warns.
#[test]
fn serve_model_cli_publishes_on_loopback_and_warns_elsewhere() {
    use std::process::{Command, Stdio};
    let dir = tempfile::tempdir().expect("tempdir");
    let path = dir.path().join("model.json");
    model_file(&volume(8), mlp(1)).save(&path).expect("save");
    let start = |bind: Option<&str>| {
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_volpaint"));
        cmd.args(["serve-model", "--port", "0", "--model"])
            .arg(&path);
        if let Some(b) = bind {
            cmd.args(["--bind", b]);
        }
        let mut child = cmd
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .expect("run volpaint");
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("stdout"))
            .read_line(&mut line)
            .expect("first line");
        let url = line
            .split_whitespace()
            .find(|w| w.starts_with("http://"))
            .unwrap_or_else(|| panic!("no URL in {line:?}"))
            .to_string();
        (child, url)
    };
    let (mut child, url) = start(None);
    assert!(url.starts_with("http://127.0.0.1:"), "{url}");
    let mut follower = ModelFollower::new(&url, options()).expect("follower");
    let m = follower.poll().expect("poll").expect("model");
    assert_eq!(m.materials[0].name, "brain");
    child.kill().expect("kill");
    let _ = child.wait();

    let (mut child, url) = start(Some("0.0.0.0"));
    assert!(url.starts_with("http://0.0.0.0:"), "{url}");
    child.kill().expect("kill");
    let out = child.wait_with_output().expect("wait");
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("reachable from other machines"), "{stderr}");
}
