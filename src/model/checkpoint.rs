//! Checkpoints in safetensors, readable from Python (`safetensors.numpy.load_file`).
//!
//! Format `hobble-dynamics-model`, version 1. Tensors (all f32):
//! - `layers.{l}.weight` [B, in, out] and `layers.{l}.bias` [B, out], l = 0 (input side) ..
//!   hidden.len() (output layer; its first D columns are the mean change of the state in
//!   normalised units, the next D, for the Gaussian model, the raw log-variance);
//! - `max_logvar`, `min_logvar` [D] (Gaussian model only);
//! - `input_norm.mean`, `input_norm.std` [in]; `target_norm.mean`, `target_norm.std` [D].
//!
//! The header metadata holds `format`, `format_version`, `config` (ModelConfig as JSON), `layout`
//! (StateLayout as JSON) and `fits`. Loading checks all of it against the tensors.

use std::collections::HashMap;
use std::path::Path;

use burn::module::Param;
use burn::prelude::*;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

use super::config::ModelConfig;
use super::dynamics::{cpu_device, DynamicsModel};
use super::ensemble::{tensor_values, EnsembleNet};
use super::error::ModelError;
use super::layout::StateLayout;
use super::normalizer::Normalizer;

pub const FORMAT: &str = "hobble-dynamics-model";
pub const FORMAT_VERSION: u32 = 1;

fn bytes_of(values: &[f32]) -> Vec<u8> {
    values.iter().flat_map(|v| v.to_le_bytes()).collect()
}

/// Serialises named f32 tensors (name, shape, values) with a metadata header.
pub(crate) fn serialize_f32(
    tensors: &[(String, Vec<usize>, Vec<f32>)],
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>, String> {
    let bytes: Vec<Vec<u8>> = tensors.iter().map(|(_, _, v)| bytes_of(v)).collect();
    let views: Vec<(String, TensorView<'_>)> = tensors
        .iter()
        .zip(&bytes)
        .map(|((name, shape, _), data)| {
            Ok((
                name.clone(),
                TensorView::new(Dtype::F32, shape.clone(), data).map_err(|e| e.to_string())?,
            ))
        })
        .collect::<Result<_, String>>()?;
    safetensors::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

/// Reads f32 tensor `name`, checking its shape and that every value is finite.
pub(crate) fn read_f32(
    tensors: &SafeTensors<'_>,
    name: &str,
    shape: &[usize],
) -> Result<Vec<f32>, String> {
    let view = tensors
        .tensor(name)
        .map_err(|_| format!("tensor `{name}` is missing"))?;
    if view.dtype() != Dtype::F32 {
        return Err(format!(
            "tensor `{name}` is {:?}, expected F32",
            view.dtype()
        ));
    }
    if view.shape() != shape {
        return Err(format!(
            "tensor `{name}` has shape {:?}, the config implies {shape:?}",
            view.shape()
        ));
    }
    let values: Vec<f32> = view
        .data()
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
        .collect();
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(format!("tensor `{name}` has a non-finite value at {i}"));
    }
    Ok(values)
}

/// The metadata header every hobble checkpoint carries: format, version, config (JSON), layout
/// (JSON) and the number of completed fits.
pub(crate) fn header(
    format: &str,
    version: u32,
    config: &impl serde::Serialize,
    layout: &StateLayout,
    fits: u64,
) -> Result<HashMap<String, String>, String> {
    let mut metadata = HashMap::new();
    metadata.insert("format".to_string(), format.to_string());
    metadata.insert("format_version".to_string(), version.to_string());
    metadata.insert(
        "config".to_string(),
        serde_json::to_string(config).map_err(|e| e.to_string())?,
    );
    metadata.insert(
        "layout".to_string(),
        serde_json::to_string(layout).map_err(|e| e.to_string())?,
    );
    metadata.insert("fits".to_string(), fits.to_string());
    Ok(metadata)
}

/// Reads [`header`] back, checking format and version: (config, layout, fits).
pub(crate) fn read_header<C: serde::de::DeserializeOwned>(
    bytes: &[u8],
    format: &str,
    version: u32,
) -> Result<(C, StateLayout, u64), String> {
    let meta = read_metadata(bytes, format, version)?;
    let field = |key: &str| {
        meta.get(key)
            .cloned()
            .ok_or_else(|| format!("metadata lacks `{key}`"))
    };
    let config: C = serde_json::from_str(&field("config")?).map_err(|e| format!("config: {e}"))?;
    let layout: StateLayout =
        serde_json::from_str(&field("layout")?).map_err(|e| format!("layout: {e}"))?;
    let fits: u64 = field("fits")?
        .parse()
        .map_err(|_| "fits is not a number".to_string())?;
    layout.validate().map_err(|e| format!("layout: {e}"))?;
    Ok((config, layout, fits))
}

/// Reads the metadata header of a safetensors file and checks its `format` and `format_version`.
fn read_metadata(
    bytes: &[u8],
    format: &str,
    version: u32,
) -> Result<HashMap<String, String>, String> {
    let (_, header) =
        SafeTensors::read_metadata(bytes).map_err(|e| format!("not a safetensors file: {e}"))?;
    let meta = header
        .metadata()
        .clone()
        .ok_or_else(|| "no metadata header".to_string())?;
    let found = meta
        .get("format")
        .cloned()
        .ok_or_else(|| "metadata lacks `format`".to_string())?;
    if found != format {
        return Err(format!("format is `{found}`, expected `{format}`"));
    }
    let found: u32 = meta
        .get("format_version")
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| "format_version is missing or not a number".to_string())?;
    if found != version {
        return Err(format!(
            "format version {found}; this hobble reads version {version}"
        ));
    }
    Ok(meta)
}

/// Writes `bytes` to `path` through a temp file and a rename, so a reader never sees half a file.
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), ModelError> {
    let tmp = path.with_extension("safetensors.part");
    let io = |source| ModelError::Io {
        path: path.display().to_string(),
        source,
    };
    std::fs::write(&tmp, bytes).map_err(io)?;
    std::fs::rename(&tmp, path).map_err(io)
}

/// Serialises the model to safetensors bytes.
pub fn to_bytes(model: &DynamicsModel) -> Result<Vec<u8>, ModelError> {
    let fail = |message: String| ModelError::Checkpoint {
        path: "<memory>".into(),
        message,
    };
    let mut tensors: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    for (l, (w, b)) in model.net.weights.iter().zip(&model.net.biases).enumerate() {
        let (values, dims) = tensor_values(&w.val());
        tensors.push((format!("layers.{l}.weight"), dims.to_vec(), values));
        let (values, dims) = tensor_values(&b.val());
        tensors.push((format!("layers.{l}.bias"), vec![dims[0], dims[2]], values));
    }
    if let (Some(max), Some(min)) = (&model.net.max_logvar, &model.net.min_logvar) {
        for (name, p) in [("max_logvar", max), ("min_logvar", min)] {
            let (values, _) = tensor_values(&p.val());
            tensors.push((name.into(), vec![values.len()], values));
        }
    }
    for (name, values) in [
        ("input_norm.mean", &model.input_norm.mean),
        ("input_norm.std", &model.input_norm.std),
        ("target_norm.mean", &model.target_norm.mean),
        ("target_norm.std", &model.target_norm.std),
    ] {
        tensors.push((name.into(), vec![values.len()], values.clone()));
    }
    let metadata = header(
        FORMAT,
        FORMAT_VERSION,
        &model.config,
        &model.layout,
        model.fits,
    )
    .map_err(fail)?;
    serialize_f32(&tensors, metadata).map_err(fail)
}

/// Writes the checkpoint atomically (temp file + rename).
pub fn save(model: &DynamicsModel, path: &Path) -> Result<(), ModelError> {
    write_atomic(path, &to_bytes(model)?)
}

pub fn load(path: &Path) -> Result<DynamicsModel, ModelError> {
    let bytes = std::fs::read(path).map_err(|source| ModelError::Io {
        path: path.display().to_string(),
        source,
    })?;
    from_bytes(&bytes).map_err(|e| match e {
        ModelError::Checkpoint { message, .. } => ModelError::Checkpoint {
            path: path.display().to_string(),
            message,
        },
        other => other,
    })
}

pub fn from_bytes(bytes: &[u8]) -> Result<DynamicsModel, ModelError> {
    let fail = |message: String| ModelError::Checkpoint {
        path: "<memory>".into(),
        message,
    };
    let (config, layout, fits): (ModelConfig, StateLayout, u64) =
        read_header(bytes, FORMAT, FORMAT_VERSION).map_err(fail)?;
    config
        .validate()
        .map_err(|e| fail(format!("config: {e}")))?;
    let tensors = SafeTensors::deserialize(bytes).map_err(|e| fail(e.to_string()))?;
    let read = |name: &str, shape: &[usize]| read_f32(&tensors, name, shape).map_err(fail);
    let shape = DynamicsModel::net_shape(&config, &layout);
    let device = cpu_device();
    let mut weights = Vec::new();
    let mut biases = Vec::new();
    let b = shape.members;
    for (l, (fan_in, fan_out)) in shape.layer_dims().into_iter().enumerate() {
        let w = read(&format!("layers.{l}.weight"), &[b, fan_in, fan_out])?;
        weights.push(Param::from_tensor(Tensor::<3>::from_data(
            TensorData::new(w, [b, fan_in, fan_out]),
            &device,
        )));
        let bias = read(&format!("layers.{l}.bias"), &[b, fan_out])?;
        biases.push(Param::from_tensor(Tensor::<3>::from_data(
            TensorData::new(bias, [b, 1, fan_out]),
            &device,
        )));
    }
    let d = shape.output_dim;
    let bound = |name: &str| -> Result<Param<Tensor<3>>, ModelError> {
        Ok(Param::from_tensor(Tensor::<3>::from_data(
            TensorData::new(read(name, &[d])?, [1, 1, d]),
            &device,
        )))
    };
    let (max_logvar, min_logvar) = if shape.probabilistic {
        (Some(bound("max_logvar")?), Some(bound("min_logvar")?))
    } else {
        (None, None)
    };
    let net = EnsembleNet {
        weights,
        biases,
        max_logvar,
        min_logvar,
        output_dim: d,
    };
    let input_norm = Normalizer {
        mean: read("input_norm.mean", &[shape.input_dim])?,
        std: read("input_norm.std", &[shape.input_dim])?,
    };
    let target_norm = Normalizer {
        mean: read("target_norm.mean", &[d])?,
        std: read("target_norm.std", &[d])?,
    };
    if input_norm
        .std
        .iter()
        .chain(&target_norm.std)
        .any(|s| *s <= 0.0)
    {
        return Err(fail("a normaliser std is not positive".into()));
    }
    Ok(DynamicsModel {
        config,
        layout,
        net,
        input_norm,
        target_norm,
        fits,
    })
}
