//! One error type for the library: each variant is a kind of culprit (a file, an image, a
//! keypoint set, weights, a config, a graph, a runtime, an output, a data file, an argument),
//! every message names the culprit, and the underlying error is kept as the `source`.
//! `report` prints the whole chain.

use std::path::PathBuf;

pub type BoxError = Box<dyn std::error::Error + Send + Sync>;

/// What went wrong with a culprit: its name (a path, an input name, a tensor, a field), a
/// message, and the error underneath, if any.
#[derive(Debug)]
pub struct Culprit {
    pub name: String,
    pub message: String,
    pub source: Option<BoxError>,
}

impl std::fmt::Display for Culprit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.name.is_empty() {
            true => f.write_str(&self.message),
            false => write!(f, "{}: {}", self.name, self.message),
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read, created or listed.
    #[error("{}", path.display())]
    File {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    /// An input image: undecodable, too small, non-finite.
    #[error(transparent)]
    Image(Culprit),
    /// A keypoint set or keypoint file.
    #[error(transparent)]
    Keypoints(Culprit),
    /// Model weights or a checkpoint: missing, extra or mis-shaped tensors, bad files.
    #[error(transparent)]
    Weights(Culprit),
    /// A model or training config (the culprit names the field).
    #[error(transparent)]
    Config(Culprit),
    /// An ONNX graph: emitting it, or a file that is not a MAN graph.
    #[error(transparent)]
    Graph(Culprit),
    /// tract or onnxruntime failed.
    #[error(transparent)]
    Runtime(Culprit),
    /// An output could not be written, or would overwrite what it must not.
    #[error(transparent)]
    Output(Culprit),
    /// An evaluation or training data file: pairs files, homographies, image folders.
    #[error(transparent)]
    Data(Culprit),
    /// An option value out of its range (named by its library name).
    #[error("{0}")]
    Argument(String),
    /// Training diverged or cannot go on.
    #[error("{0}")]
    Training(String),
    #[error("eager model")]
    Eager(#[from] candle_core::Error),
}

pub type Result<T, E = Error> = std::result::Result<T, E>;

fn culprit(name: impl std::fmt::Display, message: impl Into<String>) -> Culprit {
    Culprit { name: name.to_string(), message: message.into(), source: None }
}

/// `Error::image(name, message)` and its siblings, one per culprit variant.
macro_rules! error_constructors {
    ($($function:ident => $variant:ident),+ $(,)?) => {
        $(
            pub fn $function(name: impl std::fmt::Display, message: impl Into<String>) -> Self {
                Error::$variant(culprit(name, message))
            }
        )+
    };
}

impl Error {
    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::File { path: path.into(), source }
    }

    error_constructors! {
        image => Image,
        keypoints => Keypoints,
        weights => Weights,
        config => Config,
        graph => Graph,
        runtime => Runtime,
        output => Output,
        data => Data,
    }

    /// The same error with `source` as the error underneath it.
    pub fn caused_by(mut self, source: impl Into<BoxError>) -> Self {
        match &mut self {
            Error::Image(c)
            | Error::Keypoints(c)
            | Error::Weights(c)
            | Error::Config(c)
            | Error::Graph(c)
            | Error::Runtime(c)
            | Error::Output(c)
            | Error::Data(c) => c.source = Some(source.into()),
            Error::File { .. } | Error::Argument(_) | Error::Training(_) | Error::Eager(_) => {}
        }
        self
    }
}

impl std::error::Error for Culprit {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        self.source.as_deref().map(|e| e as &(dyn std::error::Error + 'static))
    }
}

/// The error and every source under it, joined by ": ", each level once.
pub fn report(error: &dyn std::error::Error) -> String {
    let mut parts = vec![error.to_string()];
    let mut next = error.source();
    while let Some(e) = next {
        let text = e.to_string();
        if parts.last() != Some(&text) {
            parts.push(text);
        }
        next = e.source();
    }
    parts.join(": ")
}
