//! onnxruntime as the cross-check runtime, through the `ort` crate with the library loaded at
//! run time (the default `ort` features download binaries, which cannot work offline).

use std::collections::BTreeMap;
use std::sync::{Mutex, OnceLock};

use ort::environment::Environment;
use ort::session::builder::GraphOptimizationLevel;
use ort::session::Session;
use ort::value::Tensor;

use super::{Input, OrtOptimisation, Output};
use crate::error::{Error, Result};

/// Where to point `ORT_DYLIB_PATH`, said in every "not found" error.
const INSTALL_HINT: &str = "set ORT_DYLIB_PATH to libonnxruntime.so.1.32.0 from the onnxruntime Python wheel \
     (`pip install onnxruntime==1.32.0`; the file is in site-packages/onnxruntime/capi/)";

/// One environment per process (ort allows no more).
fn environment() -> Result<&'static Environment> {
    // The culprit (the library, or the variable that names none) and what is wrong with it.
    static ENV: OnceLock<std::result::Result<Environment, (String, String)>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = std::env::var_os("ORT_DYLIB_PATH").ok_or_else(|| {
            ("ORT_DYLIB_PATH".to_string(), format!("not set, so onnxruntime's library is not found: {INSTALL_HINT}"))
        })?;
        let library = format!("onnxruntime library {}", path.to_string_lossy());
        if !std::path::Path::new(&path).exists() {
            return Err((library, format!("does not exist: {INSTALL_HINT}")));
        }
        ort::init_from(&path)
            .map_err(|e| (library.clone(), format!("cannot be loaded: {e} ({INSTALL_HINT})")))?
            .with_name("man")
            .build()
            .map_err(|e| (library.clone(), format!("loaded, but onnxruntime cannot start: {e}")))
    })
    .as_ref()
    .map_err(|(culprit, message)| Error::runtime(culprit, message.clone()))
}

/// Whether the onnxruntime library loads.
pub fn check_available() -> Result<()> {
    environment().map(|_| ())
}

pub struct OrtEngine {
    session: Mutex<Session>,
    /// Names the graph in errors.
    origin: String,
}

impl OrtEngine {
    pub fn new(bytes: &[u8], origin: &str, threads: usize, level: OrtOptimisation) -> Result<Self> {
        let env = environment()?;
        let fail = |e: ort::Error| Error::runtime(origin, "onnxruntime").caused_by(e);
        let level = match level {
            OrtOptimisation::Extended => GraphOptimizationLevel::Level2,
            OrtOptimisation::All => GraphOptimizationLevel::All,
        };
        let session = Session::builder(env)
            .map_err(fail)?
            .with_optimization_level(level)
            .map_err(|e| fail(e.into()))?
            .with_intra_threads(threads.max(1))
            .map_err(|e| fail(e.into()))?
            .commit_from_memory(bytes)
            .map_err(fail)?;
        Ok(Self { session: Mutex::new(session), origin: origin.to_string() })
    }
}

impl OrtEngine {
    pub fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>> {
        let fail = |e: ort::Error| Error::runtime(&self.origin, "onnxruntime").caused_by(e);
        let values = inputs
            .into_iter()
            .map(|i| {
                let tensor = Tensor::from_array((i.shape.clone(), i.data)).map_err(fail)?;
                Ok((i.name, tensor))
            })
            .collect::<Result<Vec<_>>>()?;
        let mut session = self.session.lock().expect("session");
        let outputs = session.run(values.iter().map(|(n, t)| (*n, t)).collect::<Vec<_>>()).map_err(fail)?;
        let mut result = BTreeMap::new();
        for (name, value) in outputs.iter() {
            let out = if let Ok((shape, data)) = value.try_extract_tensor::<i64>() {
                Output::I64(shape.iter().map(|&d| d as usize).collect(), data.to_vec())
            } else {
                let (shape, data) = value.try_extract_tensor::<f32>().map_err(fail)?;
                Output::F32(shape.iter().map(|&d| d as usize).collect(), data.to_vec())
            };
            result.insert(name.to_string(), out);
        }
        Ok(result)
    }
}
