//! safetensors in and out: validated f32 tensors under upstream names, the config in metadata,
//! and the seeded random initialiser (the same rule as `train/init_weights.py`).

use std::cell::RefCell;
use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use crate::config::{Modalities, ModelConfig};
use crate::error::{Error, Result};
use crate::rng;

/// `__metadata__` key holding the [`ModelConfig`] JSON.
pub const META_CONFIG: &str = "config";
/// `__metadata__` key saying whether the weights were trained (`"true"`) or randomly initialised.
pub const META_TRAINED: &str = "trained";
/// `__metadata__` key naming the input modalities the weights were trained on (`LMH`, `LM`, `L`).
pub const META_MODALITIES: &str = "modalities";
/// `__metadata__` key naming the file format.
pub const META_FORMAT: &str = "format";
pub const FORMAT_WEIGHTS: &str = "topodiffuser-weights/1";

/// Keys an upstream checkpoint carries that inference does not use (`spec/upstream_unused.tsv`).
const UPSTREAM_UNUSED: &str = include_str!("../spec/upstream_unused.tsv");

fn upstream_unused() -> impl Iterator<Item = &'static str> {
    UPSTREAM_UNUSED.lines().filter(|l| !l.starts_with('#') && !l.starts_with("key\t")).filter_map(|l| l.split('\t').next())
}

struct RawTensor {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

/// A safetensors file read into memory, with typed, validating accessors.
pub struct TensorFile {
    pub path: PathBuf,
    pub metadata: HashMap<String, String>,
    tensors: HashMap<String, RawTensor>,
}

impl TensorFile {
    pub fn open(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let bytes = crate::input_file::read_bytes(path)?;
        Self::from_bytes(path, &bytes)
    }

    /// Parses `bytes`; `path` only labels error messages.
    pub fn from_bytes(path: &Path, bytes: &[u8]) -> Result<Self> {
        let bad = |e: safetensors::SafeTensorError| {
            Error::input(path, metadata_not_text(bytes).unwrap_or_else(|| format!("not a valid safetensors file: {e}")))
        };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(bad)?;
        let st = SafeTensors::deserialize(bytes).map_err(bad)?;
        let tensors = st
            .iter()
            .map(|(name, view)| {
                (name.to_string(), RawTensor { dtype: view.dtype(), shape: view.shape().to_vec(), bytes: view.data().to_vec() })
            })
            .collect();
        Ok(TensorFile { path: path.to_path_buf(), metadata: meta.metadata().clone().unwrap_or_default(), tensors })
    }

    /// Drops tensor `name` (e.g. the non-weight tensors of a fixture that doubles as a weights file).
    pub fn remove(&mut self, name: &str) {
        self.tensors.remove(name);
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(String::as_str)
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    pub fn shape(&self, name: &str) -> Option<&[usize]> {
        self.tensors.get(name).map(|t| t.shape.as_slice())
    }

    fn err(&self, tensor: &str, what: impl Into<String>) -> Error {
        Error::Tensor { path: self.path.clone(), tensor: tensor.to_string(), what: what.into() }
    }

    /// The f32 tensor `name`, whatever its shape; refuses other dtypes and non-finite values.
    pub fn f32_any(&self, name: &str) -> Result<(Vec<usize>, Vec<f32>)> {
        let t = self.tensors.get(name).ok_or_else(|| self.err(name, "missing"))?;
        if t.dtype != Dtype::F32 {
            return Err(self.err(name, format!("dtype {:?}, expected F32", t.dtype)));
        }
        let data: Vec<f32> = t.bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
        if let Some(i) = data.iter().position(|v| !v.is_finite()) {
            return Err(self.err(name, format!("non-finite value {} at flat index {i}", data[i])));
        }
        Ok((t.shape.clone(), data))
    }

    /// The f32 tensor `name` of exactly `shape`.
    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        if let Some(s) = self.shape(name) {
            if s != shape {
                return Err(self.err(name, format!("shape {s:?}, expected {shape:?}")));
            }
        }
        Ok(self.f32_any(name)?.1)
    }

    /// The i64 tensor `name`, whatever its shape (timesteps in fixtures, BN counters).
    pub fn i64_any(&self, name: &str) -> Result<(Vec<usize>, Vec<i64>)> {
        let t = self.tensors.get(name).ok_or_else(|| self.err(name, "missing"))?;
        if t.dtype != Dtype::I64 {
            return Err(self.err(name, format!("dtype {:?}, expected I64", t.dtype)));
        }
        Ok((t.shape.clone(), t.bytes.chunks_exact(8).map(|b| i64::from_le_bytes(b.try_into().unwrap())).collect()))
    }

    /// The i32 tensor `name` (bit patterns in fixtures).
    pub fn i32_any(&self, name: &str) -> Result<(Vec<usize>, Vec<i32>)> {
        let t = self.tensors.get(name).ok_or_else(|| self.err(name, "missing"))?;
        if t.dtype != Dtype::I32 {
            return Err(self.err(name, format!("dtype {:?}, expected I32", t.dtype)));
        }
        Ok((t.shape.clone(), t.bytes.chunks_exact(4).map(|b| i32::from_le_bytes(b.try_into().unwrap())).collect()))
    }

    /// The model config: from metadata, or from `preset` for a file that has none (a converted
    /// upstream checkpoint). A file whose config disagrees with an explicit preset is refused.
    pub fn config(&self, preset: Option<&str>) -> Result<ModelConfig> {
        let mut cfg = self.stored_config(preset)?;
        // train/train.py also records the input modalities as their own metadata key.
        if let Some(m) = self.metadata.get(META_MODALITIES) {
            let m: Modalities = m.parse().map_err(|e| Error::input(&self.path, format!("metadata `{META_MODALITIES}`: {e}")))?;
            if !cfg.modalities.is_all() && cfg.modalities != m {
                return Err(Error::input(
                    &self.path,
                    format!("metadata `{META_MODALITIES}` is {} but `config.modalities` is {}", m.as_str(), cfg.modalities.as_str()),
                ));
            }
            cfg.modalities = m;
        }
        Ok(cfg)
    }

    fn stored_config(&self, preset: Option<&str>) -> Result<ModelConfig> {
        // The config's own error, under this file's name and the metadata key.
        let parse = |json: &str| {
            ModelConfig::from_json(json).map_err(|e| Error::input(&self.path, format!("metadata `config`: {}", e.into_detail())))
        };
        match (self.metadata.get(META_CONFIG), preset) {
            (Some(json), None) => parse(json),
            (Some(json), Some(p)) => {
                let stored = parse(json)?;
                let wanted = ModelConfig::preset(p)?;
                if stored != wanted {
                    return Err(Error::input(
                        &self.path,
                        format!(
                            "metadata `config` (preset `{}`) differs from --preset {p}; drop --preset to use the file's config",
                            stored.name
                        ),
                    ));
                }
                Ok(stored)
            }
            (None, Some(p)) => ModelConfig::preset(p),
            (None, None) => Err(Error::input(
                &self.path,
                "no `config` in __metadata__ (a converted upstream checkpoint?): pass an explicit preset, e.g. --preset paper",
            )),
        }
    }

    /// Whether the file says it holds trained weights (`"true"` or `"false"`). Files without the
    /// key (upstream checkpoints) are taken as trained.
    pub fn trained(&self) -> Result<bool> {
        match self.metadata.get(META_TRAINED).map(String::as_str) {
            None | Some("true") => Ok(true),
            Some("false") => Ok(false),
            Some(other) => {
                Err(Error::input(&self.path, format!("metadata `{META_TRAINED}`: expected \"true\" or \"false\", got {other:?}")))
            }
        }
    }
}

/// Why a header that safetensors refused did, when the reason is a `__metadata__` value that is
/// not a string (a config written as a JSON object rather than as JSON text): the key, which
/// safetensors' own error (a column number) does not name.
fn metadata_not_text(bytes: &[u8]) -> Option<String> {
    let len = usize::try_from(u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?)).ok()?;
    let header: serde_json::Value = serde_json::from_slice(bytes.get(8..8usize.checked_add(len)?)?).ok()?;
    let (key, kind) = header.get("__metadata__")?.as_object()?.iter().find_map(|(key, value)| {
        let kind = match value {
            serde_json::Value::String(_) => return None,
            serde_json::Value::Null => "null",
            serde_json::Value::Bool(_) => "a boolean",
            serde_json::Value::Number(_) => "a number",
            serde_json::Value::Array(_) => "an array",
            serde_json::Value::Object(_) => "an object",
        };
        Some((key, kind))
    })?;
    Some(format!("`__metadata__` key `{key}`: expected a string (safetensors metadata maps names to strings; a config is JSON text in one), got {kind}"))
}

/// Writes f32 tensors (name, shape, data) and metadata as a safetensors file.
pub fn write_f32(path: &Path, tensors: &[(String, Vec<usize>, Vec<f32>)], metadata: HashMap<String, String>) -> Result<()> {
    let views: Vec<(String, TensorView)> = tensors
        .iter()
        .map(|(n, s, d)| {
            let view = TensorView::new(Dtype::F32, s.clone(), bytemuck::cast_slice(d)).expect("shape matches data");
            (n.clone(), view)
        })
        .collect();
    let bytes = safetensors::serialize(views, Some(metadata)).map_err(|e| Error::input(path, format!("cannot serialise: {e}")))?;
    std::fs::write(path, bytes).map_err(|e| Error::io(path, e))
}

/// The random initialiser's value for one tensor (must equal `train/init_weights.py`):
/// normals `n` from the init stream named `name`, then
/// `running_mean`: 0.1 n; `running_var`: exp(0.25 n); `bias`: 0.1 n;
/// 1-D `weight` (norm gamma): 1 + 0.1 n; other `weight`: n / √(∏ shape[1..]).
pub fn init_tensor(seed: u64, name: &str, shape: &[usize]) -> Vec<f32> {
    let numel = shape.iter().product();
    let fan_in: usize = shape.iter().skip(1).product();
    let rule = |n: f64| -> f64 {
        if name.ends_with("running_mean") {
            0.1 * n
        } else if name.ends_with("running_var") {
            (0.25 * n).exp()
        } else if name.ends_with("bias") {
            0.1 * n
        } else if shape.len() == 1 {
            1.0 + 0.1 * n
        } else {
            n / (fan_in as f64).sqrt()
        }
    };
    rng::init_normals(seed, name, numel).into_iter().map(|n| rule(n as f64) as f32).collect()
}

enum Source {
    File(TensorFile),
    Init { seed: u64 },
}

/// A tensor as drawn: its shape, and its data when the source generated it (a file's tensors
/// are not kept twice).
type Drawn = (Vec<usize>, Option<Vec<f32>>);

/// Where the model builder draws its tensors from, recording every name it asks for.
pub struct WeightSource {
    source: Source,
    used: RefCell<BTreeMap<String, Drawn>>,
}

impl WeightSource {
    pub fn file(file: TensorFile) -> Self {
        WeightSource { source: Source::File(file), used: RefCell::default() }
    }

    /// Random weights with non-trivial BatchNorm statistics, from `seed` (see [`init_tensor`]).
    pub fn init(seed: u64) -> Self {
        WeightSource { source: Source::Init { seed }, used: RefCell::default() }
    }

    /// The tensor `name`, which must have `shape`.
    pub fn tensor(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let (data, keep) = match &self.source {
            Source::File(f) => (f.f32(name, shape)?, false),
            Source::Init { seed } => (init_tensor(*seed, name, shape), true),
        };
        self.used.borrow_mut().insert(name.to_string(), (shape.to_vec(), keep.then(|| data.clone())));
        Ok(data)
    }

    /// Refuses tensors that are neither used, nor upstream leftovers, nor BatchNorm counters.
    pub fn check_unused(&self) -> Result<()> {
        let Source::File(f) = &self.source else { return Ok(()) };
        let used = self.used.borrow();
        let mut unknown: Vec<&str> = f
            .names()
            .filter(|n| !used.contains_key(*n))
            .filter(|n| !upstream_unused().any(|u| u == *n))
            .filter(|n| {
                // `<bn>.num_batches_tracked` is fine wherever `<bn>.running_mean` was used.
                !n.strip_suffix("num_batches_tracked").is_some_and(|p| used.contains_key(&format!("{p}running_mean")))
            })
            .collect();
        unknown.sort();
        match unknown.first() {
            None => Ok(()),
            Some(first) => Err(Error::Tensor {
                path: f.path.clone(),
                tensor: first.to_string(),
                what: format!("unknown tensor for this config ({} unknown in all)", unknown.len()),
            }),
        }
    }

    /// Every tensor drawn so far from a generated source, under its upstream name (what `init`
    /// writes to disk). Empty for a file source.
    pub fn drawn(&self) -> Vec<(String, Vec<usize>, Vec<f32>)> {
        self.used.borrow().iter().filter_map(|(n, (s, d))| Some((n.clone(), s.clone(), d.clone()?))).collect()
    }
}
