//! A real server on 127.0.0.1:0 with the real engine and tiny deterministic weights, plus
//! seams to hold work in flight (a gate the workers wait on before each batch) or fail it.

use drsc::engine::{Engine, EngineConfig, Factory, HookAction, Hooks, Infer};
use drsc::infer::{Correct, Model, NetworkCorrector, RsPair, Schedule};
use drsc::net::NetConfig;
use drsc::server::{self, metrics::Metrics, AppState, Limits, ServerConfig, WsConfig};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::time::Duration;
use tch::Device;

/// A network small enough that a 48x40 pair takes milliseconds on one CPU thread.
pub fn tiny_config() -> NetConfig {
    NetConfig {
        flow_channels: [8, 8, 8, 8],
        context_channels: 4,
        fusion_channels: 4,
    }
}

pub fn tiny_corrector(max_batch: usize) -> NetworkCorrector {
    NetworkCorrector::new(Model::deterministic(tiny_config(), 1.0, Device::Cpu))
        .with_max_batch(max_batch)
}

/// Workers wait here before each batch while the gate is closed.
#[derive(Clone, Default)]
pub struct Gate {
    inner: Arc<(Mutex<(bool, usize)>, Condvar)>,
}

impl Gate {
    pub fn close(&self) {
        self.inner.0.lock().unwrap().0 = true;
    }
    pub fn open(&self) {
        self.inner.0.lock().unwrap().0 = false;
        self.inner.1.notify_all();
    }
    /// Batches that reached the gate so far.
    pub fn entered(&self) -> usize {
        self.inner.0.lock().unwrap().1
    }
    pub fn pass(&self) {
        let (m, cv) = &*self.inner;
        let mut g = m.lock().unwrap();
        g.1 += 1;
        while g.0 {
            g = cv.wait(g).unwrap();
        }
    }
    /// Waits (async) until `n` batches reached the gate; panics after 20 s.
    pub async fn wait_entered(&self, n: usize) {
        wait_until(|| self.entered() >= n, "batches to reach the gate").await;
    }
}

/// Polls `cond` every 10 ms for up to 20 s.
pub async fn wait_until(mut cond: impl FnMut() -> bool, what: &str) {
    for _ in 0..2000 {
        if cond() {
            return;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    panic!("timed out waiting for {what}");
}

/// Options of a test server.
pub struct Opts {
    pub engine: EngineConfig,
    pub server: ServerConfig,
    /// Batches to fail (injected panic) before behaving.
    pub fail_batches: usize,
    /// Warm-up waits for this gate to open (readiness tests).
    pub hold_warmup: Option<Gate>,
    /// Workers run the training-free geometric corrector instead of the network.
    pub geometric: bool,
    /// `/v1/*` requires a token from this file (watched for changes).
    pub api_keys: Option<std::path::PathBuf>,
    /// Workers also run the other corrector (geometric beside the network, the network beside
    /// the geometric), which a request names with `method`.
    pub alternative: bool,
}

impl Default for Opts {
    fn default() -> Self {
        Self {
            engine: EngineConfig {
                workers: 1,
                threads: Some(1),
                queue_capacity: 16,
                max_batch: 4,
                batch_delay: Duration::from_millis(1),
                warmup_size: (32, 32),
            },
            server: ServerConfig {
                limits: Limits {
                    max_body_bytes: 1 << 20,
                    max_pixels: 64 * 64,
                    max_frames: 16,
                },
                request_timeout: Duration::from_secs(20),
                drain_timeout: Duration::from_secs(20),
                max_concurrent_requests: 128,
                max_inflight_pixels: drsc::server::DEFAULT_MAX_INFLIGHT_PIXELS,
                ws: WsConfig {
                    default_window: 4,
                    max_window: 8,
                    ping_interval: Duration::from_secs(5),
                    idle_timeout: Duration::from_secs(20),
                    max_sessions: 16,
                    max_session_bytes: 64 << 20,
                },
                rig: None,
                cors: None,
            },
            fail_batches: 0,
            hold_warmup: None,
            geometric: false,
            api_keys: None,
            alternative: false,
        }
    }
}

pub struct TestServer {
    pub addr: SocketAddr,
    pub state: AppState,
    pub engine: Arc<Engine>,
    pub gate: Gate,
    shutdown: Option<tokio::sync::oneshot::Sender<()>>,
    pub handle: Option<tokio::task::JoinHandle<std::io::Result<()>>>,
}

impl TestServer {
    pub async fn start(opts: Opts) -> Self {
        let gate = Gate::default();
        let fails = Arc::new(AtomicUsize::new(opts.fail_batches));
        let g = gate.clone();
        let hooks = Hooks {
            before_batch: Some(Arc::new(move |_, _| {
                g.pass();
                let left = fails.load(Ordering::SeqCst);
                if left > 0 {
                    fails.store(left - 1, Ordering::SeqCst);
                    return HookAction::Panic;
                }
                HookAction::Continue
            })),
        };
        let max_batch = opts.engine.max_batch;
        let hold = opts.hold_warmup.clone();
        let geometric = opts.geometric;
        let factory: Factory = Arc::new(move |_| {
            if let Some(h) = &hold {
                h.pass();
            }
            if geometric {
                return Ok(Box::new(drsc::infer::Geometric::default()));
            }
            Ok(Box::new(tiny_corrector(max_batch)))
        });
        let mut factories = vec![factory];
        if opts.alternative {
            factories.push(Arc::new(move |_| {
                Ok(if geometric {
                    Box::new(tiny_corrector(max_batch)) as Box<dyn Correct>
                } else {
                    Box::new(drsc::infer::Geometric::default())
                })
            }));
        }
        let metrics = Metrics::new().unwrap();
        let engine =
            Engine::start_with(opts.engine, factories, hooks, metrics.engine.clone()).unwrap();
        let mut state = AppState::new(engine.clone(), opts.server, metrics);
        if let Some(path) = &opts.api_keys {
            let keys = Arc::new(drsc::server::auth::ApiKeys::load(path).unwrap());
            keys.watch();
            state = state.with_api_keys(keys);
        }
        let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        let (tx, rx) = tokio::sync::oneshot::channel::<()>();
        let handle = tokio::spawn(server::serve_tcp(listener, state.clone(), async move {
            let _ = rx.await;
        }));
        Self {
            addr,
            state,
            engine,
            gate,
            shutdown: Some(tx),
            handle: Some(handle),
        }
    }

    /// Starts and waits until ready.
    pub async fn ready(opts: Opts) -> Self {
        let s = Self::start(opts).await;
        let e = s.engine.clone();
        wait_until(|| e.health().ready, "workers to be ready").await;
        s
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{path}", self.addr)
    }

    pub fn ws_url(&self) -> String {
        format!("ws://{}/v1/stream", self.addr)
    }

    /// Triggers graceful shutdown (the serve task keeps running until drained).
    pub fn trigger_shutdown(&mut self) {
        if let Some(tx) = self.shutdown.take() {
            let _ = tx.send(());
        }
    }

    /// Shuts down and waits for `serve` to return.
    pub async fn stop(mut self) {
        self.gate.open();
        self.trigger_shutdown();
        if let Some(h) = self.handle.take() {
            tokio::time::timeout(Duration::from_secs(30), h)
                .await
                .expect("serve did not return after shutdown")
                .unwrap()
                .unwrap();
        }
    }
}

/// A ready server with the geometric corrector, taking pairs up to `side × side`.
pub async fn geometric_server(side: usize) -> TestServer {
    let mut o = Opts {
        geometric: true,
        ..Opts::default()
    };
    o.server.limits.max_pixels = side * side;
    TestServer::ready(o).await
}

/// A `[3, H, W]` image in [0, 1] as PNG bytes.
pub fn tensor_png(t: &tch::Tensor) -> Vec<u8> {
    drsc::imageio::encode_png(&drsc::imageio::RgbImage::from_tensor(t).unwrap()).unwrap()
}

/// A rig whose b2t camera sees the scene shifted by `dx` pixels against t2b.
pub fn shifted_rig(side: usize, dx: f64) -> drsc::rig::Rig {
    let mut rig = drsc::rig::Rig::identity((side, side));
    rig.homography[0][2] = dx;
    rig
}

/// A PNG of `w`x`h` with a pattern depending on `seed`.
pub fn png(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| {
        image::Rgb([
            ((x * 7 + seed * 13) % 256) as u8,
            ((y * 5 + seed * 29) % 256) as u8,
            (((x + y) * 3 + seed * 7) % 256) as u8,
        ])
    });
    let mut c = std::io::Cursor::new(Vec::new());
    img.write_to(&mut c, image::ImageFormat::Png).unwrap();
    c.into_inner()
}

/// A 16-bit PNG of `w`x`h` whose samples use all 16 bits, with a pattern depending on `seed`.
pub fn png16(w: u32, h: u32, seed: u32) -> Vec<u8> {
    let img = image::ImageBuffer::<image::Rgb<u16>, _>::from_fn(w, h, |x, y| {
        let v = |k: u32| (900 + x * 811 + y * 997 + (k + seed) * 3001 + (x * y * 37) % 251) as u16;
        image::Rgb([v(0), v(1), v(2)])
    });
    let mut c = std::io::Cursor::new(Vec::new());
    image::DynamicImage::ImageRgb16(img)
        .write_to(&mut c, image::ImageFormat::Png)
        .unwrap();
    c.into_inner()
}

/// `png` mirrored left to right: what a beam-splitter's reflected camera records.
pub fn mirrored(png: &[u8]) -> Vec<u8> {
    let img = image::load_from_memory(png).unwrap().to_rgb8();
    let mut c = std::io::Cursor::new(Vec::new());
    image::imageops::flip_horizontal(&img)
        .write_to(&mut c, image::ImageFormat::Png)
        .unwrap();
    c.into_inner()
}

/// The frames the engine must produce for a pair, computed directly (`[N]` RGB8 buffers).
pub fn expected_frames(t2b: &[u8], b2t: &[u8], schedule: &Schedule) -> Vec<Vec<u8>> {
    let a = drsc::imageio::decode(t2b, "t2b").unwrap();
    let b = drsc::imageio::decode(b2t, "b2t").unwrap();
    let pair = RsPair::from_images(&a, &b).unwrap();
    let frames = tiny_corrector(4).correct(&pair, schedule).unwrap();
    drsc::engine::batching::to_rgb8(&frames, a.height, a.width).unwrap()
}

/// Max absolute difference of two 8-bit buffers.
pub fn max_u8_diff(a: &[u8], b: &[u8]) -> u8 {
    assert_eq!(a.len(), b.len(), "buffer sizes");
    a.iter()
        .zip(b)
        .map(|(x, y)| x.abs_diff(*y))
        .max()
        .unwrap_or(0)
}

/// Decodes a PNG to interleaved RGB8 `(w, h, bytes)`.
pub fn decode_rgb8(png: &[u8]) -> (u32, u32, Vec<u8>) {
    let img = image::load_from_memory(png).unwrap().to_rgb8();
    (img.width(), img.height(), img.into_raw())
}

/// A multipart form with the two parts.
pub fn form(t2b: Vec<u8>, b2t: Vec<u8>) -> reqwest::multipart::Form {
    reqwest::multipart::Form::new()
        .part(
            "t2b",
            reqwest::multipart::Part::bytes(t2b).file_name("t2b.png"),
        )
        .part(
            "b2t",
            reqwest::multipart::Part::bytes(b2t).file_name("b2t.png"),
        )
}

/// The value of a metric line `name{labels} value` (first match of the prefix).
pub fn metric(text: &str, prefix: &str) -> Option<f64> {
    text.lines()
        .filter(|l| !l.starts_with('#'))
        .find(|l| l.starts_with(prefix))
        .and_then(|l| l.rsplit(' ').next())
        .and_then(|v| v.parse().ok())
}
