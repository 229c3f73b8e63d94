//! Bounded memory at the limits: a `drsc serve` process flooded with pairs at `--max-pixels`
//! and `--max-frames` refuses what does not fit its `--max-inflight-pixels` budget (429), and
//! its resident memory stays under the stated bound:
//! RSS after warm-up + 24 bytes per budget pixel + the request bodies in flight + 64 MiB.

use std::io::Read;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// `VmRSS` / `VmHWM` of a process, bytes.
fn mem(pid: u32, field: &str) -> u64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let line = s.lines().find(|l| l.starts_with(field)).unwrap();
    let kb: u64 = line.split_whitespace().nth(1).unwrap().parse().unwrap();
    kb * 1024
}

/// A noise PNG (incompressible, so the upload is as large as the limit allows).
fn noise_png(w: u32, h: u32, seed: u64) -> Vec<u8> {
    let mut x = seed.wrapping_mul(6364136223846793005).wrapping_add(1);
    let img = image::RgbImage::from_fn(w, h, |_, _| {
        x = x
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let v = (x >> 33) as u32;
        image::Rgb([v as u8, (v >> 8) as u8, (v >> 16) as u8])
    });
    let mut c = std::io::Cursor::new(Vec::new());
    img.write_to(&mut c, image::ImageFormat::Png).unwrap();
    c.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn rss_stays_bounded_at_the_limits() {
    if !std::path::Path::new("/proc/self/status").exists() {
        panic!("this test reads /proc (Linux)");
    }
    const SIDE: u32 = 512;
    const FRAMES: usize = 16;
    let px = (SIDE * SIDE) as usize;
    let budget = 2 * px * (FRAMES + 2); // two pairs at the limits
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let child = Command::new(env!("CARGO_BIN_EXE_drsc"))
        .args([
            "serve",
            "--method",
            "geometric",
            "--workers",
            "1",
            "--threads",
            "1",
        ])
        .args(["--listen", &format!("127.0.0.1:{port}")])
        .args(["--max-pixels", &px.to_string()])
        .args(["--max-frames", &FRAMES.to_string()])
        .args(["--max-inflight-pixels", &budget.to_string()])
        .args(["--queue-capacity", "64", "--max-body-mb", "4"])
        .env_remove("DRSC_API_KEYS_FILE")
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut server = Server(child);
    let pid = server.0.id();
    let base_url = format!("http://127.0.0.1:{port}");
    let c = reqwest::Client::builder()
        .timeout(Duration::from_secs(300))
        .build()
        .unwrap();
    let mut ready = false;
    for _ in 0..600 {
        if let Ok(r) = c.get(format!("{base_url}/v2/health/ready")).send().await {
            if r.status() == 200 {
                ready = true;
                break;
            }
        }
        if let Ok(Some(st)) = server.0.try_wait() {
            let mut err = String::new();
            let _ = server.0.stderr.take().unwrap().read_to_string(&mut err);
            panic!("server exited {st}: {err}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    assert!(ready, "server not ready");
    let (a, b) = (noise_png(SIDE, SIDE, 1), noise_png(SIDE, SIDE, 2));
    let url = format!("{base_url}/v1/correct?frames={FRAMES}");
    let post = |c: reqwest::Client, a: Vec<u8>, b: Vec<u8>, url: String| async move {
        let form = reqwest::multipart::Form::new()
            .part("t2b", reqwest::multipart::Part::bytes(a).file_name("a.png"))
            .part("b2t", reqwest::multipart::Part::bytes(b).file_name("b.png"));
        let r = c.post(url).multipart(form).send().await.unwrap();
        let st = r.status().as_u16();
        let _ = r.bytes().await;
        st
    };
    // Warm-up: one pair through every stage, so the baseline holds the worker's own memory.
    assert_eq!(
        post(c.clone(), a.clone(), b.clone(), url.clone()).await,
        200
    );
    let base = mem(pid, "VmRSS:");
    let n = 40;
    let tasks: Vec<_> = (0..n)
        .map(|_| tokio::spawn(post(c.clone(), a.clone(), b.clone(), url.clone())))
        .collect();
    let mut statuses = Vec::new();
    for t in tasks {
        statuses.push(t.await.unwrap());
    }
    let peak = mem(pid, "VmHWM:");
    let ok = statuses.iter().filter(|&&s| s == 200).count();
    let refused = statuses.iter().filter(|&&s| s == 429).count();
    assert_eq!(ok + refused, n, "only 200 and 429: {statuses:?}");
    assert!(ok >= 2 && refused >= 1, "{ok} served, {refused} refused");
    let bodies = (n * (a.len() + b.len())) as u64;
    let bound = base + 24 * budget as u64 + bodies + (64 << 20);
    eprintln!(
        "RSS after warm-up {} MiB, peak {} MiB, bound {} MiB ({ok} served, {refused} refused)",
        base >> 20,
        peak >> 20,
        bound >> 20
    );
    assert!(peak <= bound, "peak RSS {peak} over the bound {bound}");
}
