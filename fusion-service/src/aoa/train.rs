//! Training the network (thesis P4 §3.4): cross-entropy of the true bin (eq. 4.5), Adam,
//! dropout 10 % after each hidden layer, batches of 2000, 20 % of the samples held out for
//! validation, stopping when the validation loss stops falling (the best weights are kept).
//!
//! Deterministic for a given random generator: the split, the initial weights (uniform in
//! ±1/√fan-in), the batch order and the dropout masks all come from it.

#![allow(clippy::cast_possible_truncation)] // the network computes in f32; bin indices are < 2³²

use std::ops::ControlFlow;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::{AdamW, Linear, Optimizer, ParamsAdamW};
use rand::seq::SliceRandom;
use rand::{Rng, RngExt};

use super::dist::{angle_error, bin_of, map_estimate, FIFTEEN_DEG};
use super::features::{Normalisation, N_FEATURES};
use super::model::{layer_shapes, AoaNet, Metadata, ModelError, TrainingSummary, WindowSpec};
use super::model::{FEATURES, FORMAT, VERSION};
use cirrus_protocol::mesh::{CIR_WINDOW_FP, CIR_WINDOW_LEN};

/// One labelled CIR: its raw features and the angle of arrival in the tag's frame, rad.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sample {
    /// [`super::features::raw`] of its window.
    pub features: [f32; N_FEATURES],
    /// The label, rad.
    pub angle: f64,
}

/// Training parameters, defaults from thesis P4 §3.4.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainParams {
    /// Hidden layer widths (thesis: 800, 400, 400).
    pub hidden: Vec<usize>,
    /// Output bins (thesis: 256).
    pub bins: usize,
    /// Dropout rate after each hidden layer (thesis: 0.1).
    pub dropout: f64,
    /// Batch size (thesis: 2000).
    pub batch: usize,
    /// Adam's learning rate.
    pub learning_rate: f64,
    /// Share of the samples held out for validation (thesis: 0.2).
    pub validation: f64,
    /// Epochs without a better validation loss before stopping.
    pub patience: usize,
    /// Epochs at most.
    pub max_epochs: usize,
}

impl Default for TrainParams {
    fn default() -> Self {
        Self {
            hidden: super::model::THESIS_HIDDEN.to_vec(),
            bins: super::dist::N_BINS,
            dropout: 0.1,
            batch: 2000,
            learning_rate: 1e-3,
            validation: 0.2,
            patience: 5,
            max_epochs: 200,
        }
    }
}

/// What the model is for and where its labels came from (into the metadata).
#[derive(Debug, Clone, PartialEq)]
pub struct Provenance {
    /// The tag's antenna.
    pub antenna: String,
    /// The radio.
    pub device: String,
    /// "truth" or "fused".
    pub labels: String,
    /// The captures.
    pub captures: Vec<String>,
}

/// One epoch, as the progress callback sees it.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EpochReport {
    /// 1-based.
    pub epoch: usize,
    /// Mean training loss (with dropout).
    pub train_loss: f64,
    /// Validation loss.
    pub validation_loss: f64,
    /// Share of validation MAP errors below 15°.
    pub validation_below_15deg: f64,
    /// Whether this epoch's weights are the best so far.
    pub best: bool,
}

/// What can stop training before it starts.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum TrainError {
    /// Too few samples to hold out a validation set and train on the rest.
    #[error("{0} samples: at least 50 are needed")]
    TooFew(usize),
    /// A parameter is out of range.
    #[error("bad training parameter: {0}")]
    Params(String),
    /// The progress callback asked to stop.
    #[error("training cancelled")]
    Cancelled,
    /// The tensor library failed.
    #[error(transparent)]
    Model(#[from] ModelError),
}

impl From<candle_core::Error> for TrainError {
    fn from(e: candle_core::Error) -> Self {
        TrainError::Model(ModelError::Tensor(e))
    }
}

/// Train a network on `samples`. `progress` sees every epoch and may stop the training
/// ([`TrainError::Cancelled`]).
pub fn train(
    samples: &[Sample],
    p: &TrainParams,
    provenance: &Provenance,
    rng: &mut impl Rng,
    progress: &mut dyn FnMut(&EpochReport) -> ControlFlow<()>,
) -> Result<AoaNet, TrainError> {
    if samples.len() < 50 {
        return Err(TrainError::TooFew(samples.len()));
    }
    if !(0.0..1.0).contains(&p.dropout)
        || !(0.0..1.0).contains(&p.validation)
        || p.batch == 0
        || p.bins < 2
        || !(p.learning_rate.is_finite() && p.learning_rate > 0.0)
    {
        return Err(TrainError::Params(format!("{p:?}")));
    }
    let dev = Device::Cpu;
    let mut order: Vec<usize> = (0..samples.len()).collect();
    order.shuffle(rng);
    let n_val = ((samples.len() as f64 * p.validation).round() as usize).max(1);
    let (val_idx, train_idx) = order.split_at(n_val);
    let rows: Vec<[f32; N_FEATURES]> = train_idx.iter().map(|&i| samples[i].features).collect();
    let norm = Normalisation::fit(&rows).ok_or(TrainError::TooFew(0))?;
    let tensors = |idx: &[usize]| -> candle_core::Result<(Tensor, Tensor)> {
        let x: Vec<f32> = idx
            .iter()
            .flat_map(|&i| norm.apply(&samples[i].features))
            .collect();
        let y: Vec<u32> = idx
            .iter()
            .map(|&i| bin_of(samples[i].angle, p.bins) as u32)
            .collect();
        Ok((
            Tensor::from_vec(x, (idx.len(), N_FEATURES), &dev)?,
            Tensor::from_vec(y, idx.len(), &dev)?,
        ))
    };
    let (x_train, y_train) = tensors(train_idx)?;
    let (x_val, y_val) = tensors(val_idx)?;
    let val_angles: Vec<f64> = val_idx.iter().map(|&i| samples[i].angle).collect();

    // Weights and biases uniform in ±1/√fan-in, from `rng`.
    let mut vars = Vec::new();
    let mut layers = Vec::new();
    for (out, inp) in layer_shapes(&p.hidden, p.bins) {
        let k = 1.0 / (inp as f64).sqrt();
        let mut uniform =
            |n: usize| -> Vec<f32> { (0..n).map(|_| rng.random_range(-k..k) as f32).collect() };
        let w = Var::from_tensor(&Tensor::from_vec(uniform(out * inp), (out, inp), &dev)?)?;
        let b = Var::from_tensor(&Tensor::from_vec(uniform(out), out, &dev)?)?;
        layers.push(Linear::new(
            w.as_tensor().clone(),
            Some(b.as_tensor().clone()),
        ));
        vars.push(w);
        vars.push(b);
    }
    let meta = |summary: TrainingSummary| Metadata {
        format: FORMAT.into(),
        version: VERSION,
        bins: p.bins,
        window: WindowSpec {
            before: CIR_WINDOW_FP,
            after: CIR_WINDOW_LEN - CIR_WINDOW_FP - 1,
        },
        features: FEATURES.into(),
        hidden: p.hidden.clone(),
        normalisation: norm.clone(),
        antenna: provenance.antenna.clone(),
        device: provenance.device.clone(),
        training: summary,
    };
    let mut net = AoaNet::from_layers(layers, meta(TrainingSummary::default()));
    let mut opt = AdamW::new(
        vars.clone(),
        ParamsAdamW {
            lr: p.learning_rate,
            weight_decay: 0.0,
            ..ParamsAdamW::default()
        },
    )?;

    let keep = 1.0 - p.dropout;
    let mut best: Option<(f64, f64, Vec<Tensor>, usize)> = None;
    let mut since_best = 0;
    let mut epoch = 0;
    let mut batch_order: Vec<u32> = (0..train_idx.len() as u32).collect();
    while epoch < p.max_epochs {
        epoch += 1;
        batch_order.shuffle(rng);
        let (mut loss_sum, mut batches) = (0.0, 0usize);
        for chunk in batch_order.chunks(p.batch) {
            let idx = Tensor::from_slice(chunk, chunk.len(), &dev)?;
            let xb = x_train.index_select(&idx, 0)?;
            let yb = y_train.index_select(&idx, 0)?;
            let mut drop = |h: &Tensor| -> candle_core::Result<Tensor> {
                if p.dropout == 0.0 {
                    return Ok(h.clone());
                }
                let n = h.elem_count();
                let mask: Vec<f32> = (0..n)
                    .map(|_| {
                        if rng.random::<f64>() < keep {
                            (1.0 / keep) as f32
                        } else {
                            0.0
                        }
                    })
                    .collect();
                h.mul(&Tensor::from_vec(mask, h.dims(), &dev)?)
            };
            let logits = net.forward(&xb, Some(&mut drop))?;
            let loss = candle_nn::loss::cross_entropy(&logits, &yb)?;
            opt.backward_step(&loss)?;
            loss_sum += f64::from(loss.to_dtype(DType::F32)?.to_scalar::<f32>()?);
            batches += 1;
        }
        let (val_loss, below) = validate(&net, &x_val, &y_val, &val_angles, p.batch)?;
        let improved = best.as_ref().is_none_or(|b| val_loss < b.0);
        if improved {
            let snapshot = vars
                .iter()
                .map(|v| v.as_tensor().copy())
                .collect::<candle_core::Result<Vec<_>>>()?;
            best = Some((val_loss, below, snapshot, epoch));
            since_best = 0;
        } else {
            since_best += 1;
        }
        let flow = progress(&EpochReport {
            epoch,
            train_loss: loss_sum / batches.max(1) as f64,
            validation_loss: val_loss,
            validation_below_15deg: below,
            best: improved,
        });
        if flow.is_break() {
            return Err(TrainError::Cancelled);
        }
        if since_best >= p.patience {
            break;
        }
    }
    let (val_loss, below, snapshot, _) = best.expect("at least one epoch ran");
    // The network's layers share the variables' storage: setting them restores the best.
    for (v, t) in vars.iter().zip(&snapshot) {
        v.set(t)?;
    }
    net.meta = meta(TrainingSummary {
        labels: provenance.labels.clone(),
        captures: provenance.captures.clone(),
        samples: train_idx.len(),
        validation_samples: val_idx.len(),
        epochs: epoch,
        validation_loss: val_loss,
        validation_below_15deg: below,
    });
    Ok(net)
}

/// Mean cross-entropy and share of MAP errors below 15° on the validation set.
fn validate(
    net: &AoaNet,
    x: &Tensor,
    y: &Tensor,
    angles: &[f64],
    batch: usize,
) -> candle_core::Result<(f64, f64)> {
    let n = angles.len();
    let (mut loss, mut hits) = (0.0, 0usize);
    let mut start = 0;
    while start < n {
        let len = batch.min(n - start);
        let xb = x.narrow(0, start, len)?;
        let yb = y.narrow(0, start, len)?;
        let logits = net.forward(&xb, None)?;
        let l = candle_nn::loss::cross_entropy(&logits, &yb)?.to_scalar::<f32>()?;
        loss += f64::from(l) * len as f64;
        let probs = candle_nn::ops::softmax_last_dim(&logits)?.to_vec2::<f32>()?;
        for (p, a) in probs.iter().zip(&angles[start..start + len]) {
            if angle_error(map_estimate(p), *a) < FIFTEEN_DEG {
                hits += 1;
            }
        }
        start += len;
    }
    Ok((loss / n as f64, hits as f64 / n as f64))
}
