//! Spawning `ffmpeg`/`ffprobe`: binary lookup, a clear error when it is missing, stderr kept for
//! error messages, children in their own process group.

use crate::{Error, Result};
use std::io::Read;
use std::os::unix::process::CommandExt;
use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Mutex};

/// How much of a child's stderr is kept for error messages (the tail).
const STDERR_TAIL: usize = 4096;

/// The `ffmpeg` binary (`DRSC_FFMPEG`, else `ffmpeg` on `PATH`).
pub fn ffmpeg_bin() -> String {
    std::env::var("DRSC_FFMPEG").unwrap_or_else(|_| "ffmpeg".into())
}

/// The `ffprobe` binary (`DRSC_FFPROBE`, else `ffprobe` on `PATH`).
pub fn ffprobe_bin() -> String {
    std::env::var("DRSC_FFPROBE").unwrap_or_else(|_| "ffprobe".into())
}

/// The error for a binary that cannot be started: names the package that provides it.
pub(crate) fn spawn_error(bin: &str, e: std::io::Error) -> Error {
    if e.kind() == std::io::ErrorKind::NotFound {
        Error::Video(format!(
            "{bin} not found: drsc reads and writes video through ffmpeg; install it \
             (Debian/Ubuntu: `apt-get install ffmpeg`, which provides ffmpeg and ffprobe) or \
             point DRSC_FFMPEG/DRSC_FFPROBE at the binaries"
        ))
    } else {
        Error::Video(format!("cannot start {bin}: {e}"))
    }
}

/// A running child whose stderr is collected (its tail) on a thread.
pub(crate) struct Proc {
    pub child: Child,
    pub bin: String,
    stderr: Arc<Mutex<Vec<u8>>>,
    reader: Option<std::thread::JoinHandle<()>>,
}

impl Proc {
    /// Spawns `bin args…` with the given stdin/stdout, stderr captured, in a new process group
    /// (so that Ctrl-C in the terminal does not reach it).
    pub fn spawn(bin: &str, args: &[String], stdin: Stdio, stdout: Stdio) -> Result<Self> {
        let mut child = Command::new(bin)
            .args(args)
            .stdin(stdin)
            .stdout(stdout)
            .stderr(Stdio::piped())
            .process_group(0)
            .spawn()
            .map_err(|e| spawn_error(bin, e))?;
        let stderr = Arc::new(Mutex::new(Vec::new()));
        let reader = child.stderr.take().map(|mut pipe| {
            let buf = Arc::clone(&stderr);
            std::thread::spawn(move || {
                let mut chunk = [0u8; 1024];
                while let Ok(n) = pipe.read(&mut chunk) {
                    if n == 0 {
                        break;
                    }
                    let mut b = buf.lock().unwrap_or_else(|p| p.into_inner());
                    b.extend_from_slice(&chunk[..n]);
                    if b.len() > 2 * STDERR_TAIL {
                        let cut = b.len() - STDERR_TAIL;
                        b.drain(..cut);
                    }
                }
            })
        });
        Ok(Self {
            child,
            bin: bin.to_string(),
            stderr,
            reader,
        })
    }

    /// The collected stderr tail (complete once the child has exited and
    /// [`Proc::wait`] returned).
    pub fn stderr_tail(&self) -> String {
        let b = self.stderr.lock().unwrap_or_else(|p| p.into_inner());
        let s = String::from_utf8_lossy(&b);
        let s = s.trim();
        let start = s.len().saturating_sub(STDERR_TAIL);
        let start = (start..s.len())
            .find(|&i| s.is_char_boundary(i))
            .unwrap_or(s.len());
        s[start..].to_string()
    }

    /// Waits for the exit; an error with ffmpeg's message unless it exited 0.
    pub fn wait(&mut self, what: &str) -> Result<()> {
        let status = self
            .child
            .wait()
            .map_err(|e| Error::Video(format!("{what}: waiting for {}: {e}", self.bin)))?;
        if let Some(r) = self.reader.take() {
            let _ = r.join();
        }
        if status.success() {
            Ok(())
        } else {
            Err(Error::Video(format!(
                "{what}: {} failed ({status}): {}",
                self.bin,
                self.stderr_tail()
            )))
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // A child still running when its owner is dropped (an error path) is stopped.
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}
