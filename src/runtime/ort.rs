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
    static ENV: OnceLock<std::result::Result<Environment, String>> = OnceLock::new();
    ENV.get_or_init(|| {
        let path = std::env::var_os("ORT_DYLIB_PATH")
            .ok_or_else(|| format!("onnxruntime library not configured: {INSTALL_HINT}"))?;
        if !std::path::Path::new(&path).exists() {
            return Err(format!("onnxruntime library {} does not exist: {INSTALL_HINT}", path.to_string_lossy()));
        }
        ort::init_from(&path)
            .map_err(|e| format!("cannot load onnxruntime from {}: {e} ({INSTALL_HINT})", path.to_string_lossy()))?
            .with_name("man")
            .build()
            .map_err(|e| format!("cannot start onnxruntime: {e}"))
    })
    .as_ref()
    .map_err(|e| Error::runtime("", e.clone()))
}

/// Whether the onnxruntime library loads.
pub fn check_available() -> Result<()> {
    environment().map(|_| ())
}

pub struct OrtEngine {
    session: Mutex<Session>,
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
        Ok(Self { session: Mutex::new(session) })
    }
}

impl OrtEngine {
    pub fn run(&self, inputs: Vec<Input>) -> Result<BTreeMap<String, Output>> {
        let fail = |e: ort::Error| Error::runtime("", "onnxruntime").caused_by(e);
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
