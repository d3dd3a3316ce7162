//! The library's one error type: every variant names the input it is about.

use std::path::{Path, PathBuf};

/// Everything that can go wrong, each case naming the file, field or argument at fault. More
/// cases may come: match with a wildcard arm.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum Error {
    /// A file could not be read or written.
    #[error("{}: {source}", path.display())]
    Io { path: PathBuf, source: std::io::Error },
    /// An input file is malformed: `what` says which part and what was expected.
    #[error("{}: {what}", path.display())]
    Input { path: PathBuf, what: String },
    /// One tensor of a weights file is missing, unknown, mis-shaped, mis-typed or not finite.
    #[error("{}: tensor `{tensor}`: {what}", path.display())]
    Tensor { path: PathBuf, tensor: String, what: String },
    /// The model configuration is inconsistent.
    #[error("config: {0}")]
    Config(String),
    /// A caller-supplied argument is out of range (K, steps, seed...).
    #[error("argument {name}: {what}")]
    Arg { name: &'static str, what: String },
    /// A prediction came out non-finite, or its first ε̂ far past the standard-normal range:
    /// weights whose values, though finite, overflow f32 through the network (the raster, the
    /// noise and the config are checked before it runs). It names the first output affected.
    #[error("prediction: {0}")]
    NonFinite(String),
    /// An executor broke one of its own guarantees: a bug in this crate.
    #[error("internal error (a bug in topodiffuser): {0}")]
    Internal(String),
    /// The GPU backend failed (no adapter, shader or pipeline error, lost device, limits).
    #[error("gpu: {0}")]
    Gpu(String),
}

impl Error {
    /// Shorthand for [`Error::Input`].
    pub fn input(path: impl AsRef<Path>, what: impl Into<String>) -> Self {
        Error::Input { path: path.as_ref().to_path_buf(), what: what.into() }
    }

    /// Shorthand for [`Error::Io`].
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io { path: path.as_ref().to_path_buf(), source }
    }

    /// What a config error says without its `config:` prefix (any other error as it prints),
    /// for reporting it under the file and field it was read from.
    pub fn into_detail(self) -> String {
        match self {
            Error::Config(what) => what,
            other => other.to_string(),
        }
    }

    /// Shorthand for [`Error::Arg`].
    pub fn arg(name: &'static str, what: impl Into<String>) -> Self {
        Error::Arg { name, what: what.into() }
    }

    /// An [`Error::Arg`] under the name its caller knows the argument by (a list's `presets` for
    /// the one preset it names, say); any other error as it is.
    pub fn for_arg(self, name: &'static str) -> Self {
        match self {
            Error::Arg { what, .. } => Error::Arg { name, what },
            other => other,
        }
    }
}

pub type Result<T, E = Error> = std::result::Result<T, E>;
