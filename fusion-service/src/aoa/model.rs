//! The CIR → AOA network (thesis P4 §3.3): 20 standardised features, three dense ReLU layers
//! (800, 400, 400), 256 logits, softmax. Stored as two files side by side: `NAME.safetensors`
//! (the weights) and `NAME.json` (the [`Metadata`]: bins, window, features, normalisation,
//! antenna and device, training summary). Loading checks one against the other and refuses a
//! mismatch with the reason.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::{Linear, Module};
use serde::{Deserialize, Serialize};

use super::features::{Normalisation, N_FEATURES};
use cirrus_protocol::mesh::{CIR_WINDOW_FP, CIR_WINDOW_LEN};

/// `format` of the metadata.
pub const FORMAT: &str = "cirrus-aoa";
/// `version` of the metadata this code reads and writes.
pub const VERSION: u32 = 1;
/// The feature set (thesis P4 §3.3).
pub const FEATURES: &str = "magnitude-10+phase-difference-10";
/// The hidden layers of the thesis.
pub const THESIS_HIDDEN: [usize; 3] = [800, 400, 400];

/// What goes wrong with a model.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ModelError {
    /// A file could not be read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What happened.
        error: std::io::Error,
    },
    /// The metadata is not valid JSON of the expected shape.
    #[error("{path}: not cirrus-aoa metadata: {reason}")]
    Metadata {
        /// The file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The weights do not match the metadata (or are not this network's).
    #[error("{path}: the weights do not match the metadata: {reason}")]
    Mismatch {
        /// The weights file.
        path: PathBuf,
        /// Why.
        reason: String,
    },
    /// The tensor library failed.
    #[error("tensor: {0}")]
    Tensor(#[from] candle_core::Error),
}

/// The CIR window the network reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct WindowSpec {
    /// Samples before the first-path sample.
    pub before: usize,
    /// Samples after it.
    pub after: usize,
}

/// How the training went.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct TrainingSummary {
    /// Where the labels came from: "truth" or "fused" (the tag filter's estimates, P4 §6.3).
    pub labels: String,
    /// The captures it was trained on.
    pub captures: Vec<String>,
    /// Training samples.
    pub samples: usize,
    /// Validation samples.
    pub validation_samples: usize,
    /// Epochs run.
    pub epochs: usize,
    /// The kept (best) validation loss.
    pub validation_loss: f64,
    /// Share of validation MAP errors below 15°.
    pub validation_below_15deg: f64,
}

/// The model's metadata (`NAME.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metadata {
    /// Always [`FORMAT`].
    pub format: String,
    /// Always [`VERSION`].
    pub version: u32,
    /// Output bins over [0, 2π).
    pub bins: usize,
    /// The CIR window.
    pub window: WindowSpec,
    /// Always [`FEATURES`].
    pub features: String,
    /// Hidden layer widths.
    pub hidden: Vec<usize>,
    /// Feature standardisation.
    pub normalisation: Normalisation,
    /// The tag's antenna (and what surrounds it): a model holds for one antenna.
    pub antenna: String,
    /// The radio.
    pub device: String,
    /// How it was trained.
    pub training: TrainingSummary,
}

impl Metadata {
    /// Whether this code can run a network so described; the reason if not.
    pub fn check(&self) -> Result<(), String> {
        if self.format != FORMAT {
            return Err(format!("format {:?}, expected {FORMAT:?}", self.format));
        }
        if self.version != VERSION {
            return Err(format!(
                "version {}, this build reads {VERSION}",
                self.version
            ));
        }
        if self.bins < 2 {
            return Err(format!("{} bins", self.bins));
        }
        let w = WindowSpec {
            before: CIR_WINDOW_FP,
            after: CIR_WINDOW_LEN - CIR_WINDOW_FP - 1,
        };
        if self.window != w {
            return Err(format!("window {:?}, the mesh carries {w:?}", self.window));
        }
        if self.features != FEATURES {
            return Err(format!(
                "features {:?}, expected {FEATURES:?}",
                self.features
            ));
        }
        if self.hidden.is_empty() || self.hidden.contains(&0) {
            return Err(format!("hidden layers {:?}", self.hidden));
        }
        if !self.normalisation.is_valid() {
            return Err("normalisation needs 20 finite means and positive deviations".into());
        }
        Ok(())
    }
}

/// Applied after each hidden layer while training.
pub(crate) type Dropout<'a> = dyn FnMut(&Tensor) -> candle_core::Result<Tensor> + 'a;

/// The network with its metadata.
#[derive(Debug, Clone)]
pub struct AoaNet {
    layers: Vec<Linear>,
    /// What the network is.
    pub meta: Metadata,
}

/// Tensor names of layer `i` of `n` (hidden layers `h0…`, then `out`).
fn names(i: usize, n: usize) -> (String, String) {
    let base = if i + 1 == n {
        "out".to_string()
    } else {
        format!("h{i}")
    };
    (format!("{base}.weight"), format!("{base}.bias"))
}

/// Layer shapes (out, in) for `hidden` and `bins`.
fn shapes(hidden: &[usize], bins: usize) -> Vec<(usize, usize)> {
    let mut dims = vec![N_FEATURES];
    dims.extend_from_slice(hidden);
    dims.push(bins);
    dims.windows(2).map(|w| (w[1], w[0])).collect()
}

impl AoaNet {
    /// A network from its layers' weight and bias tensors.
    pub(crate) fn from_layers(layers: Vec<Linear>, meta: Metadata) -> Self {
        Self { layers, meta }
    }

    /// Logits of a batch of standardised features `[n, 20]`; `dropout`, when given, is
    /// applied after each hidden layer (training only).
    pub(crate) fn forward(
        &self,
        x: &Tensor,
        mut dropout: Option<&mut Dropout<'_>>,
    ) -> candle_core::Result<Tensor> {
        let mut h = x.clone();
        let last = self.layers.len() - 1;
        for (i, l) in self.layers.iter().enumerate() {
            h = l.forward(&h)?;
            if i < last {
                h = h.relu()?;
                if let Some(d) = dropout.as_mut() {
                    h = d(&h)?;
                }
            }
        }
        Ok(h)
    }

    /// The AOA distributions of raw feature rows (standardised here with the model's
    /// normalisation): one `bins`-long probability vector per row.
    pub fn predict(&self, rows: &[[f32; N_FEATURES]]) -> Result<Vec<Vec<f32>>, ModelError> {
        if rows.is_empty() {
            return Ok(Vec::new());
        }
        let flat: Vec<f32> = rows
            .iter()
            .flat_map(|r| self.meta.normalisation.apply(r))
            .collect();
        let x = Tensor::from_vec(flat, (rows.len(), N_FEATURES), &Device::Cpu)?;
        let p = candle_nn::ops::softmax_last_dim(&self.forward(&x, None)?)?;
        Ok(p.to_vec2::<f32>()?)
    }

    /// Write `path` (the weights, safetensors) and its metadata beside it
    /// ([`metadata_path`]).
    pub fn save(&self, path: &Path) -> Result<(), ModelError> {
        let mut tensors: HashMap<String, Tensor> = HashMap::new();
        let n = self.layers.len();
        for (i, l) in self.layers.iter().enumerate() {
            let (w, b) = names(i, n);
            tensors.insert(w, l.weight().clone());
            if let Some(bias) = l.bias() {
                tensors.insert(b, bias.clone());
            }
        }
        candle_core::safetensors::save(&tensors, path)?;
        let meta = metadata_path(path);
        let json = serde_json::to_string_pretty(&self.meta).map_err(|e| ModelError::Metadata {
            path: meta.clone(),
            reason: e.to_string(),
        })?;
        std::fs::write(&meta, json + "\n").map_err(|error| ModelError::Io { path: meta, error })
    }

    /// Read `path` and its metadata; refuse weights that do not match the metadata.
    pub fn load(path: &Path) -> Result<Self, ModelError> {
        let meta_path = metadata_path(path);
        let text = std::fs::read_to_string(&meta_path).map_err(|error| ModelError::Io {
            path: meta_path.clone(),
            error,
        })?;
        let meta: Metadata = serde_json::from_str(&text).map_err(|e| ModelError::Metadata {
            path: meta_path.clone(),
            reason: e.to_string(),
        })?;
        meta.check().map_err(|reason| ModelError::Metadata {
            path: meta_path.clone(),
            reason,
        })?;
        let bytes = std::fs::read(path).map_err(|error| ModelError::Io {
            path: path.to_path_buf(),
            error,
        })?;
        let mismatch = |reason: String| ModelError::Mismatch {
            path: path.to_path_buf(),
            reason,
        };
        let mut tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
            .map_err(|e| mismatch(format!("not safetensors: {e}")))?;
        let shapes = shapes(&meta.hidden, meta.bins);
        let n = shapes.len();
        let mut layers = Vec::with_capacity(n);
        for (i, (out, inp)) in shapes.into_iter().enumerate() {
            let (wn, bn) = names(i, n);
            let take = |tensors: &mut HashMap<String, Tensor>, name: &str, dims: &[usize]| {
                let t = tensors
                    .remove(name)
                    .ok_or_else(|| mismatch(format!("no tensor {name}")))?;
                if t.dims() != dims {
                    return Err(mismatch(format!(
                        "{name} is {:?}, the metadata makes it {dims:?}",
                        t.dims()
                    )));
                }
                if t.dtype() != DType::F32 {
                    return Err(mismatch(format!("{name} is {:?}, not f32", t.dtype())));
                }
                let finite = t
                    .flatten_all()
                    .and_then(|f| f.to_vec1::<f32>())
                    .map(|v| v.iter().all(|x| x.is_finite()))
                    .unwrap_or(false);
                if !finite {
                    return Err(mismatch(format!("{name} holds non-finite values")));
                }
                Ok(t)
            };
            let w = take(&mut tensors, &wn, &[out, inp])?;
            let b = take(&mut tensors, &bn, &[out])?;
            layers.push(Linear::new(w, Some(b)));
        }
        if let Some(extra) = tensors.keys().next() {
            return Err(mismatch(format!(
                "tensor {extra} is not part of this network"
            )));
        }
        Ok(Self { layers, meta })
    }
}

/// The metadata file of weights `path`: the same name with extension `json`.
pub fn metadata_path(path: &Path) -> PathBuf {
    path.with_extension("json")
}

/// Layer shapes for a network of `hidden` layers and `bins` outputs (out, in).
pub(crate) fn layer_shapes(hidden: &[usize], bins: usize) -> Vec<(usize, usize)> {
    shapes(hidden, bins)
}

#[cfg(test)]
mod tests {
    use super::*;

    proptest::proptest! {
        #![proptest_config(proptest::prelude::ProptestConfig::with_cases(2000))]
        /// Any bytes as metadata and weights: a load error, never a panic.
        #[test]
        fn arbitrary_model_files_are_refused(meta in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200),
                                             weights in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..200)) {
            let dir = std::env::temp_dir().join(format!("cirrus-model-fuzz-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("m.safetensors");
            std::fs::write(metadata_path(&path), &meta).unwrap();
            std::fs::write(&path, &weights).unwrap();
            assert!(AoaNet::load(&path).is_err());
        }

        /// Good metadata and arbitrary bytes as the weights (the safetensors reader's input).
        #[test]
        fn arbitrary_weights_under_good_metadata_are_refused(weights in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..400)) {
            let dir = std::env::temp_dir().join(format!("cirrus-model-fuzz-w-{}", std::process::id()));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("m.safetensors");
            std::fs::write(metadata_path(&path), serde_json::to_string(&good_meta()).unwrap()).unwrap();
            // Half the cases: a real safetensors header in front of the noise.
            let mut bytes = Vec::new();
            if weights.first().is_some_and(|b| b % 2 == 0) {
                let header = br#"{"out.weight":{"dtype":"F32","shape":[2,2],"data_offsets":[0,16]}}"#;
                bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
                bytes.extend_from_slice(header);
            }
            bytes.extend_from_slice(&weights);
            std::fs::write(&path, &bytes).unwrap();
            assert!(AoaNet::load(&path).is_err());
        }
    }

    fn good_meta() -> Metadata {
        Metadata {
            format: FORMAT.into(),
            version: VERSION,
            bins: 8,
            window: WindowSpec {
                before: 2,
                after: 8,
            },
            features: FEATURES.into(),
            hidden: vec![4],
            normalisation: Normalisation {
                mean: vec![0.0; N_FEATURES],
                std: vec![1.0; N_FEATURES],
            },
            antenna: "a".into(),
            device: "dw1000".into(),
            training: TrainingSummary::default(),
        }
    }
}
