//! `drsc loadtest`: concurrent REST clients against a local server; prints a markdown table
//! (throughput, latency percentiles, engine/queue/codec times, server overhead).

use super::correct::TimingArgs;
use crate::client::loadtest::{self, LoadOptions};
use crate::{Error, Result};
use std::path::PathBuf;

#[derive(Debug, clap::Args)]
pub struct LoadtestArgs {
    /// Server base URL (loopback only).
    #[arg(long, default_value = "http://127.0.0.1:8080")]
    pub url: String,
    /// The t2b image to send (default: a synthetic pair of --size).
    #[arg(long, requires = "b2t")]
    pub t2b: Option<PathBuf>,
    #[arg(long, requires = "t2b")]
    pub b2t: Option<PathBuf>,
    /// Size of the synthetic pair, WxH.
    #[arg(long, default_value = "256x256")]
    pub size: String,
    #[command(flatten)]
    pub timing: TimingArgs,
    /// Concurrent clients, one level after the other.
    #[arg(long, value_delimiter = ',', default_value = "1,4,16")]
    pub concurrency: Vec<usize>,
    /// Requests per level.
    #[arg(long, default_value_t = 100)]
    pub requests: usize,
    /// Unmeasured requests first.
    #[arg(long, default_value_t = 5)]
    pub warmup: usize,
    /// Response format requested.
    #[arg(long, default_value = "zip")]
    pub format: String,
    /// Also write the results as JSON here.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// A smooth synthetic PNG pair (t2b, b2t shifted by 3 pixels).
pub fn synthetic_pair(w: u32, h: u32) -> Result<(Vec<u8>, Vec<u8>)> {
    let img = |shift: u32| {
        image::RgbImage::from_fn(w, h, |x, y| {
            let x = x + shift;
            image::Rgb([
                ((x * 255) / w.max(1)) as u8,
                ((y * 255) / h.max(1)) as u8,
                (((x + y) * 127) / (w + h).max(1)) as u8,
            ])
        })
    };
    let png = |i: image::RgbImage| {
        let mut c = std::io::Cursor::new(Vec::new());
        i.write_to(&mut c, image::ImageFormat::Png)
            .map(|_| c.into_inner())
            .map_err(|e| Error::InvalidArgument(e.to_string()))
    };
    Ok((png(img(0))?, png(img(3))?))
}

pub fn run(a: LoadtestArgs) -> Result<()> {
    let (t2b, b2t) = match (&a.t2b, &a.b2t) {
        (Some(t), Some(b)) => (
            std::fs::read(t).map_err(|e| Error::io(t, e))?,
            std::fs::read(b).map_err(|e| Error::io(b, e))?,
        ),
        _ => {
            let bad = || Error::InvalidArgument(format!("bad --size {:?} (WxH)", a.size));
            let (w, h) = a.size.split_once('x').ok_or_else(bad)?;
            synthetic_pair(w.parse().map_err(|_| bad())?, h.parse().map_err(|_| bad())?)?
        }
    };
    let t = &a.timing;
    let mut q = Vec::new();
    if let Some(n) = t.frames {
        q.push(format!("frames={n}"));
    }
    if let Some(ts) = &t.times {
        let s: Vec<String> = ts.iter().map(|x| x.to_string()).collect();
        q.push(format!("times={}", s.join(",")));
    }
    if let Some(f) = t.fps {
        q.push(format!("fps={f}"));
    }
    if let Some(r) = t.readout_us {
        q.push(format!("readout_us={r}"));
    }
    let opts = LoadOptions {
        base_url: a.url.clone(),
        t2b,
        b2t,
        query: q.join("&"),
        concurrency: a.concurrency.clone(),
        requests: a.requests.max(1),
        warmup: a.warmup,
        format: a.format.clone(),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .map_err(|e| Error::io("tokio runtime", e))?;
    let reports = rt.block_on(loadtest::run(&opts))?;
    print!("{}", loadtest::table(&reports));
    if let Some(path) = &a.json {
        super::write_json(path, &reports)?;
    }
    Ok(())
}
