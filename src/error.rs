//! The library's error type.

use std::path::PathBuf;

/// Everything that can go wrong in the library. Each variant names the problem so that the CLI
/// can print one clear line and the server can map it to a status code.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A caller-supplied value is out of range or malformed (times, frame counts, flags).
    #[error("{0}")]
    InvalidArgument(String),
    /// An input image could not be used (size mismatch, too small, too large).
    #[error("{0}")]
    InvalidImage(String),
    /// An image file or buffer is in a format drsc does not read.
    #[error("unsupported image format: {0}")]
    UnsupportedFormat(String),
    /// An image could not be decoded.
    #[error("cannot decode image {what}: {reason}")]
    Decode { what: String, reason: String },
    /// A weights file does not fit the network.
    #[error("weights {path}: {problems}")]
    Weights { path: String, problems: String },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// The requested device is not available.
    #[error("{0}")]
    Device(String),
    /// libtorch reported an error.
    #[error("libtorch: {0}")]
    Torch(#[from] tch::TchError),
    /// No model was given and none is embedded.
    #[error("{0}")]
    NoModel(String),
    /// An image could not be encoded (an internal failure, not the client's input).
    #[error("cannot encode {what}: {reason}")]
    Encode { what: String, reason: String },
    /// The work was abandoned: its requester went away or its deadline passed.
    #[error("cancelled: {0}")]
    Cancelled(String),
    /// A failure inside drsc that no input explains (serialisation, metrics registry,
    /// non-finite training loss, a broken invariant).
    #[error("internal error: {0}")]
    Internal(String),
    /// A video could not be read or written (ffmpeg missing or failing, mismatched inputs).
    #[error("{0}")]
    Video(String),
    /// A rig calibration file is missing fields, has another version or invalid values.
    #[error("rig file {path}: {problem}")]
    Rig { path: String, problem: String },
}

/// `Result` with [`Error`].
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    pub(crate) fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.into(),
            source,
        }
    }
}
