//! The replay format: a start state and a list of actions in, one JSON line
//! per step out. `vdfp-gpu env replay` and the Gymnasium equality tests
//! share it.
//!
//! Input: `{"qpos": [...], "qvel": [...], "actions": [[...], ...]}`; other
//! fields are ignored (the golden fixtures keep Gymnasium's answers beside
//! them). Output, per step: `{"obs": [...], "reward": r, "terminated": b,
//! "truncated": b, "info": {...}}`, plus `"unstable": "why"` if MuJoCo gave
//! up. Replay stops after the step that ends the episode.

use serde_json::{Map, Value, json};

use super::{EnvError, Step, Task};

/// A parsed replay input.
#[derive(Clone, Debug, PartialEq)]
pub struct ReplayInput {
    pub qpos: Vec<f64>,
    pub qvel: Vec<f64>,
    pub actions: Vec<Vec<f64>>,
}

impl ReplayInput {
    /// Parses the JSON text; `source` names the file in errors, which give
    /// the field and index that is wrong.
    pub fn parse(text: &str, source: &str) -> Result<Self, EnvError> {
        let err = |message: String| EnvError::Replay { path: source.to_string(), message };
        let root: Value = serde_json::from_str(text).map_err(|e| err(format!("not valid JSON: {e}")))?;
        let object =
            root.as_object().ok_or_else(|| err("expected a JSON object with qpos, qvel and actions".into()))?;
        let field = |name: &str| object.get(name).ok_or_else(|| err(format!("missing field {name:?}")));
        let numbers = |value: &Value, name: &str| -> Result<Vec<f64>, EnvError> {
            let items = value.as_array().ok_or_else(|| err(format!("{name} must be an array of numbers")))?;
            items
                .iter()
                .enumerate()
                .map(|(i, v)| v.as_f64().ok_or_else(|| err(format!("{name}[{i}] is not a number: {v}"))))
                .collect()
        };
        let qpos = numbers(field("qpos")?, "qpos")?;
        let qvel = numbers(field("qvel")?, "qvel")?;
        let rows = field("actions")?.as_array().ok_or_else(|| err("actions must be an array of arrays".into()))?;
        let actions = rows
            .iter()
            .enumerate()
            .map(|(i, row)| numbers(row, &format!("actions[{i}]")))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(ReplayInput { qpos, qvel, actions })
    }

    /// Checks lengths against the task before anything runs, so a bad file
    /// fails with its field and index rather than midway.
    pub fn check(&self, task: &Task, source: &str) -> Result<(), EnvError> {
        let err = |message: String| EnvError::Replay { path: source.to_string(), message };
        if self.qpos.len() != task.nq() {
            return Err(err(format!(
                "qpos has {} values, {} needs {}",
                self.qpos.len(),
                task.kind().name(),
                task.nq()
            )));
        }
        if self.qvel.len() != task.nv() {
            return Err(err(format!(
                "qvel has {} values, {} needs {}",
                self.qvel.len(),
                task.kind().name(),
                task.nv()
            )));
        }
        for (i, a) in self.actions.iter().enumerate() {
            if a.len() != task.action_dim() {
                return Err(err(format!(
                    "actions[{i}] has {} values, {} takes {}",
                    a.len(),
                    task.kind().name(),
                    task.action_dim()
                )));
            }
        }
        Ok(())
    }
}

/// Runs the replay; returns the steps up to and including the one that ends the episode.
pub fn replay(task: &mut Task, input: &ReplayInput, source: &str) -> Result<Vec<Step>, EnvError> {
    input.check(task, source)?;
    task.reset_to(&input.qpos, &input.qvel)?;
    let mut steps = Vec::new();
    for action in &input.actions {
        let step = task.step(action)?;
        let done = step.done();
        steps.push(step);
        if done {
            break;
        }
    }
    Ok(steps)
}

/// One output line's JSON object.
pub fn step_json(step: &Step) -> Value {
    let info: Map<String, Value> = step.info.iter().map(|(k, v)| (k.to_string(), json!(v))).collect();
    let mut line = json!({
        "obs": step.obs,
        "reward": step.reward,
        "terminated": step.terminated,
        "truncated": step.truncated,
        "info": info,
    });
    if let Some(why) = &step.unstable {
        line["unstable"] = json!(why);
    }
    line
}
