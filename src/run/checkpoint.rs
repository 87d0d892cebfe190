//! Checkpoints: `checkpoint/model.safetensors` (every parameter by name and
//! shape, with its Adam moments as `<name>.adam_m` / `<name>.adam_v`; dense
//! weights are `[inputs, outputs]`, the transpose of PyTorch's
//! `Linear.weight`; a conv bank's weights are one 1-D tensor, its groups of
//! same-height filters in order, each `[count, height, features]`),
//! `checkpoint/replay.safetensors` (the stored episodes) and
//! `checkpoint/state.json` (step, episode, RNG counters, last losses and the
//! config the state belongs to).
//!
//! Writes are atomic: everything goes to `checkpoint.tmp/`, then the old
//! checkpoint is moved aside, the new one renamed into place and the old one
//! removed. A crash at any point leaves a complete `checkpoint/` or
//! `checkpoint.old/`, and [`load`] takes whichever is complete.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};

use super::{RunError, io_error};

/// The small part of a checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainerState {
    pub algo: String,
    /// The next env step to run.
    pub step: u64,
    /// Training episodes finished.
    pub episode: u64,
    pub counters: Vec<u32>,
    /// Last losses read back, by metric name.
    pub losses: Vec<(String, Option<f64>)>,
    /// The algorithm's own counters (e.g. VDFP's return-model updates).
    pub agent: serde_json::Value,
    /// Evaluations done.
    pub evaluations: u64,
    /// The resolved config (TOML) without run-folder settings; a resume checks it.
    pub model_config: String,
}

/// A named f32 tensor and the shape its safetensors entry records
/// (row-major). Loading goes by name and length, so checkpoints written
/// before shapes were recorded (every tensor 1-D) still load.
#[derive(Clone, Debug, PartialEq)]
pub struct NamedTensor {
    pub name: String,
    pub shape: Vec<usize>,
    pub data: Vec<f32>,
}

/// A whole checkpoint in memory.
#[derive(Clone, Debug)]
pub struct Checkpoint {
    pub state: TrainerState,
    /// Parameters and Adam moments.
    pub tensors: Vec<NamedTensor>,
    /// The replay store as named flat tensors (each algorithm's own layout).
    pub replay: Vec<(String, Vec<f32>)>,
}

fn views<'a>(tensors: impl Iterator<Item = (&'a str, Vec<usize>, &'a [f32])>) -> Result<Vec<(String, TensorView<'a>)>, safetensors::SafeTensorError> {
    tensors.map(|(name, shape, data)| Ok((name.to_string(), TensorView::new(Dtype::F32, shape, bytemuck::cast_slice(data))?))).collect()
}

/// Every tensor of a safetensors file, flattened, with its shape, sorted by name.
fn read_tensors(path: &Path) -> Result<Vec<NamedTensor>, RunError> {
    let bytes = std::fs::read(path).map_err(|e| io_error(path, e))?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| io_error(path, format!("not a safetensors file: {e}")))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(io_error(path, format!("tensor {name} is {:?}, expected F32", view.dtype())));
        }
        let data: Vec<f32> = view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.push(NamedTensor { name, shape: view.shape().to_vec(), data });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// Writes `ckpt` into `<run>/checkpoint/` atomically (see the module docs).
pub fn save(run: &Path, ckpt: &Checkpoint) -> Result<(), RunError> {
    let tmp = run.join("checkpoint.tmp");
    let live = run.join("checkpoint");
    let old = run.join("checkpoint.old");
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp).map_err(|e| io_error(&tmp, e))?;
    }
    std::fs::create_dir(&tmp).map_err(|e| io_error(&tmp, e))?;
    let model = tmp.join("model.safetensors");
    let meta: Option<HashMap<String, String>> = Some(HashMap::from([("format".to_string(), "vdfp-gpu checkpoint; weights [inputs, outputs]".to_string())]));
    let model_views = views(ckpt.tensors.iter().map(|t| (t.name.as_str(), t.shape.clone(), t.data.as_slice())));
    safetensors::serialize_to_file(model_views.map_err(|e| io_error(&model, e))?, &meta, &model).map_err(|e| io_error(&model, e))?;
    let replay_path = tmp.join("replay.safetensors");
    let replay_views = views(ckpt.replay.iter().map(|(name, data)| (name.as_str(), vec![data.len()], data.as_slice())));
    safetensors::serialize_to_file(replay_views.map_err(|e| io_error(&replay_path, e))?, &None, &replay_path).map_err(|e| io_error(&replay_path, e))?;
    let state_path = tmp.join("state.json");
    let json = serde_json::to_vec_pretty(&ckpt.state).expect("state serialises");
    std::fs::write(&state_path, json).map_err(|e| io_error(&state_path, e))?;
    for f in ["model.safetensors", "replay.safetensors", "state.json"] {
        let p = tmp.join(f);
        std::fs::File::open(&p).and_then(|f| f.sync_all()).map_err(|e| io_error(&p, e))?;
    }
    if live.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| io_error(&old, e))?;
        }
        std::fs::rename(&live, &old).map_err(|e| io_error(&live, e))?;
    }
    std::fs::rename(&tmp, &live).map_err(|e| io_error(&tmp, e))?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| io_error(&old, e))?;
    }
    Ok(())
}

/// Where the complete checkpoint of a run is, if any.
pub fn find(run: &Path) -> Option<PathBuf> {
    ["checkpoint", "checkpoint.old"].into_iter().map(|d| run.join(d)).find(|d| d.join("state.json").is_file() && d.join("model.safetensors").is_file() && d.join("replay.safetensors").is_file())
}

/// Reads the run's checkpoint.
pub fn load(run: &Path) -> Result<Checkpoint, RunError> {
    let dir = find(run).ok_or_else(|| RunError::NotARun { path: run.to_path_buf(), message: "it has no complete checkpoint".into() })?;
    let state_path = dir.join("state.json");
    let text = std::fs::read_to_string(&state_path).map_err(|e| io_error(&state_path, e))?;
    let state: TrainerState = serde_json::from_str(&text).map_err(|e| io_error(&state_path, format!("not a trainer state: {e}")))?;
    let tensors = read_tensors(&dir.join("model.safetensors"))?;
    let replay = read_tensors(&dir.join("replay.safetensors"))?.into_iter().map(|t| (t.name, t.data)).collect();
    Ok(Checkpoint { state, tensors, replay })
}
