//! Checkpoints: `checkpoint/model.safetensors` (every parameter by name and
//! shape, with its Adam moments as `<name>.adam_m` / `<name>.adam_v`; dense
//! weights are `[inputs, outputs]`, the transpose of PyTorch's
//! `Linear.weight`; a conv bank's weights are one 1-D tensor, its groups of
//! same-height filters in order, each `[count, height, features]`),
//! `checkpoint/replay.safetensors` (the stored episodes) and
//! `checkpoint/state.json` (step, episode, RNG counters, last losses and the
//! config the state belongs to).
//!
//! `checkpoint/manifest.json` records the SHA-256 of the three files, and
//! [`load`] verifies them, naming a corrupt file (checkpoints of older
//! binaries have no manifest and load unverified).
//!
//! Writes are atomic: everything goes to `checkpoint.tmp/` and is synced,
//! then the old checkpoint is moved aside, the new one renamed into place and
//! the old one removed, syncing the run folder after each rename. A crash or
//! a power loss at any point leaves a complete `checkpoint/` or
//! `checkpoint.old/`, and [`find`] (which `train --resume`, `eval` and
//! `sweep` all use) takes whichever is complete.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::{RunError, io_error, sync_dir};

/// The files of a checkpoint, each checksummed in its manifest.
const FILES: [&str; 3] = ["model.safetensors", "replay.safetensors", "state.json"];
const MANIFEST: &str = "manifest.json";

/// What `manifest.json` records: each file's SHA-256, in hex.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    pub sha256: std::collections::BTreeMap<String, String>,
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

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
    /// Seconds of training before this checkpoint (`wall_time` continues from it on resume).
    #[serde(default)]
    pub wall_time: f64,
    /// An evaluation reached `run.stop_at_return`: the run is finished
    /// before `total_steps`.
    #[serde(default)]
    pub reached_stop_return: bool,
    /// Written beside a `manifest.json` (every checkpoint since this field
    /// exists): without one, the checkpoint is damaged. Checkpoints of older
    /// binaries lack both and load unverified.
    #[serde(default)]
    pub checksummed: bool,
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

fn views<'a>(
    tensors: impl Iterator<Item = (&'a str, Vec<usize>, &'a [f32])>,
) -> Result<Vec<(String, TensorView<'a>)>, safetensors::SafeTensorError> {
    tensors
        .map(|(name, shape, data)| {
            Ok((name.to_string(), TensorView::new(Dtype::F32, shape, bytemuck::cast_slice(data))?))
        })
        .collect()
}

/// Every tensor of a safetensors file's bytes, flattened, with its shape, sorted by name.
fn read_tensors(path: &Path, bytes: &[u8]) -> Result<Vec<NamedTensor>, RunError> {
    let st = safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| io_error(path, format!("not a safetensors file: {e}")))?;
    let mut out = Vec::new();
    for (name, view) in st.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(io_error(path, format!("tensor {name} is {:?}, expected F32", view.dtype())));
        }
        let data: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        out.push(NamedTensor { name, shape: view.shape().to_vec(), data });
    }
    out.sort_by(|a, b| a.name.cmp(&b.name));
    Ok(out)
}

/// The file a run folder keeps its policy in when it has no checkpoint: the
/// deterministic actor's parameters alone (a few hundred KB where a
/// checkpoint with its replay takes tens of MB), for the runs committed
/// under `results/`, which `eval`, `act` and `export` read as they would a
/// checkpoint.
pub const POLICY_FILE: &str = "policy.safetensors";

/// Whether a checkpoint tensor is the policy's: the actor's parameters
/// (`actor.*`), not their Adam moments nor any target copy.
fn is_policy_tensor(name: &str) -> bool {
    name.starts_with("actor.") && !name.ends_with(".adam_m") && !name.ends_with(".adam_v")
}

/// Whether `run` keeps only its policy: a policy file and no complete checkpoint.
pub fn has_only_policy(run: &Path) -> bool {
    find(run).is_none() && run.join(POLICY_FILE).is_file()
}

/// Writes the policy of `ckpt` to `file`; returns how many tensors it holds.
pub fn save_policy(file: &Path, ckpt: &Checkpoint) -> Result<usize, RunError> {
    let policy = ckpt.tensors.iter().filter(|t| is_policy_tensor(&t.name));
    let meta: Option<HashMap<String, String>> = Some(HashMap::from([
        ("format".to_string(), "vdfp-gpu policy; weights [inputs, outputs]".to_string()),
        ("step".to_string(), ckpt.state.step.to_string()),
        // Evaluation episodes draw their start states by the evaluation count: kept, `eval` sees the same ones.
        ("evaluations".to_string(), ckpt.state.evaluations.to_string()),
    ]));
    let views = views(policy.map(|t| (t.name.as_str(), t.shape.clone(), t.data.as_slice())));
    let views = views.map_err(|e| io_error(file, e))?;
    let count = views.len();
    let bytes = safetensors::serialize(views, &meta).map_err(|e| io_error(file, e))?;
    crate::run::atomic_write(file, &bytes)?;
    Ok(count)
}

/// A run folder's policy file.
pub struct Policy {
    pub tensors: Vec<NamedTensor>,
    /// The step it was trained to, and the evaluations run by then.
    pub step: u64,
    pub evaluations: u64,
}

/// Reads a run folder's policy file.
pub fn load_policy(run: &Path) -> Result<Policy, RunError> {
    let path = run.join(POLICY_FILE);
    let bytes = std::fs::read(&path).map_err(|e| io_error(&path, e))?;
    let (_, meta) = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| io_error(&path, format!("not a safetensors file: {e}")))?;
    let number = |key: &str| -> Result<u64, RunError> {
        let value = meta.metadata().as_ref().and_then(|m| m.get(key)).and_then(|s| s.parse().ok());
        value.ok_or_else(|| io_error(&path, format!("it names no {key} (not a vdfp-gpu policy file)")))
    };
    let (step, evaluations) = (number("step")?, number("evaluations")?);
    let tensors = read_tensors(&path, &bytes)?;
    if tensors.is_empty() || !tensors.iter().all(|t| is_policy_tensor(&t.name)) {
        return Err(io_error(&path, "it holds no actor, or tensors that are not the actor's"));
    }
    Ok(Policy { tensors, step, evaluations })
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
    let meta: Option<HashMap<String, String>> =
        Some(HashMap::from([("format".to_string(), "vdfp-gpu checkpoint; weights [inputs, outputs]".to_string())]));
    let model_views = views(ckpt.tensors.iter().map(|t| (t.name.as_str(), t.shape.clone(), t.data.as_slice())));
    safetensors::serialize_to_file(model_views.map_err(|e| io_error(&model, e))?, &meta, &model)
        .map_err(|e| io_error(&model, e))?;
    let replay_path = tmp.join("replay.safetensors");
    let replay_views = views(ckpt.replay.iter().map(|(name, data)| (name.as_str(), vec![data.len()], data.as_slice())));
    safetensors::serialize_to_file(replay_views.map_err(|e| io_error(&replay_path, e))?, &None, &replay_path)
        .map_err(|e| io_error(&replay_path, e))?;
    let state_path = tmp.join("state.json");
    let json = serde_json::to_vec_pretty(&ckpt.state).expect("state serialises");
    std::fs::write(&state_path, json).map_err(|e| io_error(&state_path, e))?;
    let mut manifest = Manifest::default();
    for f in FILES {
        let p = tmp.join(f);
        let bytes = std::fs::read(&p).map_err(|e| io_error(&p, e))?;
        manifest.sha256.insert(f.to_string(), sha256_hex(&bytes));
    }
    let manifest_path = tmp.join(MANIFEST);
    std::fs::write(&manifest_path, serde_json::to_vec_pretty(&manifest).expect("a manifest serialises"))
        .map_err(|e| io_error(&manifest_path, e))?;
    for f in FILES.iter().chain(&[MANIFEST]) {
        let p = tmp.join(f);
        std::fs::File::open(&p).and_then(|f| f.sync_all()).map_err(|e| io_error(&p, e))?;
    }
    sync_dir(&tmp)?;
    if live.exists() {
        if old.exists() {
            std::fs::remove_dir_all(&old).map_err(|e| io_error(&old, e))?;
        }
        std::fs::rename(&live, &old).map_err(|e| io_error(&live, e))?;
        sync_dir(run)?;
    }
    std::fs::rename(&tmp, &live).map_err(|e| io_error(&tmp, e))?;
    sync_dir(run)?;
    if old.exists() {
        std::fs::remove_dir_all(&old).map_err(|e| io_error(&old, e))?;
        sync_dir(run)?;
    }
    Ok(())
}

/// Where the complete checkpoint of a run is, if any: `checkpoint/`, or
/// `checkpoint.old/` where a crash between the writer's two renames left only it.
pub fn find(run: &Path) -> Option<PathBuf> {
    ["checkpoint", "checkpoint.old"]
        .into_iter()
        .map(|d| run.join(d))
        .find(|d| FILES.iter().all(|f| d.join(f).is_file()))
}

/// Why the run has checkpoint folders but no complete one (files missing
/// from each), or `None` where it has a complete one or none at all. The
/// writer never leaves a folder in part (see the module's doc), so this is damage.
pub fn incomplete(run: &Path) -> Option<String> {
    if find(run).is_some() {
        return None;
    }
    // A folder or file that cannot be read (permission denied, a file where a folder should
    // be) is named with its cause: it is not the same as no checkpoint.
    let unreadable = |path: &Path| match std::fs::metadata(path) {
        Err(e) if e.kind() != std::io::ErrorKind::NotFound => Some(e.to_string()),
        _ => None,
    };
    if let Some(e) = unreadable(run) {
        return Some(format!("it cannot be read ({e})"));
    }
    let mut partial = Vec::new();
    for d in ["checkpoint", "checkpoint.old"] {
        let folder = run.join(d);
        if let Some(e) = unreadable(&folder) {
            partial.push(format!("{d}/ cannot be read ({e})"));
            continue;
        }
        if folder.exists() && !folder.is_dir() {
            partial.push(format!("{d} is a file, not a folder"));
            continue;
        }
        if !folder.is_dir() {
            continue;
        }
        let mut missing = Vec::new();
        for f in FILES {
            match unreadable(&folder.join(f)) {
                Some(e) => partial.push(format!("{d}/{f} cannot be read ({e})")),
                None if !folder.join(f).is_file() => missing.push(f),
                None => {}
            }
        }
        if !missing.is_empty() {
            partial.push(format!("{d}/ lacks {}", missing.join(" and ")));
        }
    }
    (!partial.is_empty()).then(|| format!("its checkpoint is incomplete or unreadable ({})", partial.join("; ")))
}

/// A checkpoint folder's files, read and checked against its manifest.
struct Verified {
    state: TrainerState,
    model: Vec<u8>,
    replay: Vec<u8>,
}

/// Reads the checkpoint in `dir`, verifying each file against its manifest.
fn read_verified(dir: &Path) -> Result<Verified, RunError> {
    let read = |f: &str| {
        let p = dir.join(f);
        std::fs::read(&p).map_err(|e| io_error(&p, e))
    };
    let (model, replay, state_bytes) = (read(FILES[0])?, read(FILES[1])?, read(FILES[2])?);
    let manifest_path = dir.join(MANIFEST);
    let state_path = dir.join(FILES[2]);
    let state: TrainerState = serde_json::from_slice(&state_bytes)
        .map_err(|e| RunError::Corrupt { path: state_path.clone(), message: format!("not a trainer state: {e}") })?;
    // Anything at the manifest's path must be a readable manifest: only a
    // checkpoint from before manifests (`checksummed` unset) may lack one.
    if std::fs::symlink_metadata(&manifest_path).is_ok() {
        let text = std::fs::read(&manifest_path).map_err(|e| io_error(&manifest_path, e))?;
        let manifest: Manifest = serde_json::from_slice(&text)
            .map_err(|e| io_error(&manifest_path, format!("not a checkpoint manifest: {e}")))?;
        for (name, bytes) in FILES.iter().zip([&model, &replay, &state_bytes]) {
            let want = manifest
                .sha256
                .get(*name)
                .ok_or_else(|| io_error(&manifest_path, format!("lists no checksum for {name}")))?;
            if sha256_hex(bytes) != *want {
                return Err(RunError::Corrupt {
                    path: dir.join(name),
                    message: format!("its SHA-256 differs from the one {} records", manifest_path.display()),
                });
            }
        }
    } else if state.checksummed {
        return Err(RunError::Corrupt {
            path: manifest_path,
            message: "it is missing, so the checkpoint's files cannot be checked".into(),
        });
    }
    Ok(Verified { state, model, replay })
}

/// Reads the run's checkpoint, verified against its manifest. A writer
/// renaming a new checkpoint into place while this reads is retried (`eval`
/// reads without the run's lock); a corrupt file is an error naming it, and
/// saying whether `checkpoint.old/` is intact.
pub fn load(run: &Path) -> Result<Checkpoint, RunError> {
    let mut last_error = None;
    for attempt in 0..5 {
        if attempt > 0 {
            std::thread::sleep(std::time::Duration::from_millis(100 * attempt));
        }
        let Some(dir) = find(run) else {
            last_error = Some(match incomplete(run) {
                Some(why) => RunError::Corrupt { path: run.to_path_buf(), message: why },
                None => RunError::NotARun { path: run.to_path_buf(), message: "it has no complete checkpoint".into() },
            });
            continue;
        };
        match read_verified(&dir) {
            Ok(v) => {
                let tensors = read_tensors(&dir.join(FILES[0]), &v.model)?;
                let replay =
                    read_tensors(&dir.join(FILES[1]), &v.replay)?.into_iter().map(|t| (t.name, t.data)).collect();
                return Ok(Checkpoint { state: v.state, tensors, replay });
            }
            Err(RunError::Corrupt { path, message }) => {
                last_error =
                    Some(RunError::Corrupt { path, message: format!("{message}{}", old_checkpoint_note(run, &dir)) });
                // A mismatch may be a writer's rename between two reads: look again.
            }
            Err(e) => last_error = Some(e),
        }
    }
    Err(last_error.expect("at least one attempt"))
}

/// What to say about `checkpoint.old/` when `bad` is corrupt.
fn old_checkpoint_note(run: &Path, bad: &Path) -> String {
    let old = run.join("checkpoint.old");
    if bad == old || !old.is_dir() {
        return "; there is no other checkpoint (checkpoint.old/) to fall back on".into();
    }
    match read_verified(&old) {
        Ok(v) => format!(
            "; {} is intact (step {}): move it to {} to resume from it",
            old.display(),
            v.state.step,
            run.join("checkpoint").display()
        ),
        Err(e) => format!("; {} is damaged too ({e})", old.display()),
    }
}

/// The state of the run's checkpoint alone (what `sweep` needs to know where a run stands).
pub fn load_state(run: &Path) -> Result<TrainerState, RunError> {
    let dir = find(run).ok_or_else(|| match incomplete(run) {
        Some(why) => RunError::Corrupt { path: run.to_path_buf(), message: why },
        None => RunError::NotARun { path: run.to_path_buf(), message: "it has no complete checkpoint".into() },
    })?;
    read_verified(&dir).map(|v| v.state)
}

/// The step the run's checkpoint resumes from, read from its `state.json`
/// alone (unverified: for messages, where reading the whole checkpoint would
/// take too long).
pub fn resume_step(run: &Path) -> Option<u64> {
    let text = std::fs::read(find(run)?.join(FILES[2])).ok()?;
    let state: serde_json::Value = serde_json::from_slice(&text).ok()?;
    state.get("step")?.as_u64()
}
