//! `vdfp-gpu export RUN --onnx FILE`: a run's deterministic actor as an ONNX
//! model, to use a policy outside vdfp-gpu.
//!
//! Every algorithm's actor is a ReLU MLP read from the checkpoint's
//! `actor.hidden{i}` and `actor.out` layers (weights stored input-major):
//! - VDFP, DDPG, DDSR and TD3: tanh of the output;
//! - SAC: tanh of the mean, the first half of the output (the second is the log-std);
//! - PPO and A2C: the Gaussian's mean, a tanh output.
//!
//! The model maps `observation` [N, obs] to `action` [N, act] in the task's
//! control range (an action in [-1, 1] scaled onto it), as `act` and
//! training do. The observation is the task's, as vdfp-gpu builds it: where
//! the run used the time feature (VDFP and DDPG by default, `env.params.time_feature`)
//! its last entry is the step in the episode divided by 1000.

use std::path::Path;

use anyhow::{Context, Result, bail};
use prost::Message;

use crate::run::checkpoint::NamedTensor;

/// A checkpoint's deterministic actor.
#[derive(Clone, Debug)]
pub struct Actor {
    /// (weight [inputs x outputs], row-major, input-major; bias [outputs]; inputs; outputs).
    pub layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)>,
    /// Output columns the action is the tanh of (the first `actions`).
    pub actions: usize,
}

impl Actor {
    /// The actor of a checkpoint of `algo`, whose tasks act in `actions` dimensions.
    pub fn from_checkpoint(algo: &str, tensors: &[NamedTensor], actions: usize) -> Result<Self> {
        let find = |name: &str| tensors.iter().find(|t| t.name == name);
        let mut names: Vec<String> =
            (0..).map(|i| format!("actor.hidden{i}")).take_while(|n| find(&format!("{n}.weight")).is_some()).collect();
        names.push("actor.out".into());
        let mut layers = Vec::new();
        for name in &names {
            let w = find(&format!("{name}.weight")).with_context(|| format!("the checkpoint has no {name}.weight"))?;
            let b = find(&format!("{name}.bias")).with_context(|| format!("the checkpoint has no {name}.bias"))?;
            let [inputs, outputs] = w.shape[..] else { bail!("{name}.weight has shape {:?}, not 2-D", w.shape) };
            if b.data.len() != outputs
                || layers.last().is_some_and(|l: &(Vec<f32>, Vec<f32>, usize, usize)| l.3 != inputs)
            {
                bail!("the actor's layer {name} does not fit its neighbours ({:?}, bias {})", w.shape, b.data.len());
            }
            layers.push((w.data.clone(), b.data.clone(), inputs, outputs));
        }
        let out = layers.last().expect("actor.out").3;
        let want = if algo == "sac" { 2 * actions } else { actions };
        if out != want {
            bail!("the {algo} actor puts out {out} values, where the task's {actions} actions need {want}");
        }
        Ok(Actor { layers, actions })
    }

    pub fn inputs(&self) -> usize {
        self.layers[0].2
    }

    /// The ONNX model: `observation` [N, inputs] -> `action` [N, actions] in `bounds`.
    pub fn onnx(&self, bounds: &[[f64; 2]], doc: &str) -> Vec<u8> {
        let mut nodes = Vec::new();
        let mut initializers = Vec::new();
        let mut x = "observation".to_string();
        for (i, (w, b, inputs, outputs)) in self.layers.iter().enumerate() {
            let (wn, bn) = (format!("layer{i}.weight"), format!("layer{i}.bias"));
            initializers.push(float_tensor(&wn, &[*inputs as i64, *outputs as i64], w));
            initializers.push(float_tensor(&bn, &[*outputs as i64], b));
            nodes.push(node("MatMul", &[&x, &wn], &format!("layer{i}.matmul")));
            nodes.push(node("Add", &[&format!("layer{i}.matmul"), &bn], &format!("layer{i}.linear")));
            x = format!("layer{i}.linear");
            if i + 1 < self.layers.len() {
                nodes.push(node("Relu", &[&x], &format!("layer{i}.relu")));
                x = format!("layer{i}.relu");
            }
        }
        if self.layers.last().expect("an output layer").3 != self.actions {
            // SAC: the mean is the first half of the output.
            initializers.push(int_tensor("mean.starts", &[0]));
            initializers.push(int_tensor("mean.ends", &[self.actions as i64]));
            initializers.push(int_tensor("mean.axes", &[1]));
            nodes.push(node("Slice", &[&x, "mean.starts", "mean.ends", "mean.axes"], "mean"));
            x = "mean".into();
        }
        nodes.push(node("Tanh", &[&x], "unit_action"));
        let scale: Vec<f32> = bounds.iter().map(|[lo, hi]| ((hi - lo) * 0.5) as f32).collect();
        let centre: Vec<f32> = bounds.iter().map(|[lo, hi]| ((hi + lo) * 0.5) as f32).collect();
        initializers.push(float_tensor("control.scale", &[self.actions as i64], &scale));
        initializers.push(float_tensor("control.centre", &[self.actions as i64], &centre));
        nodes.push(node("Mul", &["unit_action", "control.scale"], "scaled_action"));
        nodes.push(node("Add", &["scaled_action", "control.centre"], "action"));
        let graph = onnx::GraphProto {
            node: nodes,
            name: "actor".into(),
            initializer: initializers,
            doc_string: doc.into(),
            input: vec![value_info("observation", self.inputs())],
            output: vec![value_info("action", self.actions)],
        };
        onnx::ModelProto {
            ir_version: 8,
            producer_name: "vdfp-gpu".into(),
            producer_version: env!("CARGO_PKG_VERSION").into(),
            doc_string: doc.into(),
            graph: Some(graph),
            opset_import: vec![onnx::OperatorSetIdProto { domain: String::new(), version: 17 }],
        }
        .encode_to_vec()
    }
}

fn node(op: &str, inputs: &[&str], output: &str) -> onnx::NodeProto {
    onnx::NodeProto {
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: vec![output.to_string()],
        name: output.to_string(),
        op_type: op.to_string(),
    }
}

fn float_tensor(name: &str, dims: &[i64], data: &[f32]) -> onnx::TensorProto {
    onnx::TensorProto {
        dims: dims.to_vec(),
        data_type: 1,
        float_data: data.to_vec(),
        int64_data: vec![],
        name: name.into(),
    }
}

fn int_tensor(name: &str, data: &[i64]) -> onnx::TensorProto {
    onnx::TensorProto {
        dims: vec![data.len() as i64],
        data_type: 7,
        float_data: vec![],
        int64_data: data.to_vec(),
        name: name.into(),
    }
}

/// A float tensor [N, width] with a symbolic batch size.
fn value_info(name: &str, width: usize) -> onnx::ValueInfoProto {
    let dim = |value: Option<i64>| onnx::Dimension {
        dim_value: value,
        dim_param: if value.is_none() { Some("batch".into()) } else { None },
    };
    onnx::ValueInfoProto {
        name: name.into(),
        r#type: Some(onnx::TypeProto {
            tensor_type: Some(onnx::TensorTypeProto {
                elem_type: 1,
                shape: Some(onnx::TensorShapeProto { dim: vec![dim(None), dim(Some(width as i64))] }),
            }),
        }),
    }
}

/// Writes `file`: the ONNX actor of the run in `run`.
pub fn export_onnx(run: &Path, file: &Path) -> Result<()> {
    let (dir, config) = crate::run::RunDir::open(run)?;
    use crate::run::checkpoint;
    // A committed run's policy file stands in for the checkpoint it was taken from.
    let (tensors, step) = if checkpoint::has_only_policy(&dir.path) {
        let policy = checkpoint::load_policy(&dir.path)?;
        (policy.tensors, policy.step)
    } else {
        let ckpt = checkpoint::load(&dir.path)?;
        (ckpt.tensors, ckpt.state.step)
    };
    let (kind, params) = config.task()?;
    let task = crate::env::Task::new(kind, params.clone(), 0)?;
    let actor = Actor::from_checkpoint(&config.algo, &tensors, task.action_dim())?;
    if actor.inputs() != task.obs_dim() {
        bail!("the actor takes {} inputs, but {} observes {}", actor.inputs(), config.env.task, task.obs_dim());
    }
    let time = if params.time_feature { ", then the time feature t/1000" } else { "" };
    let doc = format!(
        "vdfp-gpu {} actor for {} at step {}: observation [N, {}] (the task's observation{time}) -> action [N, {}] in the task's control range",
        crate::report::paper_name(&config.algo),
        config.env.task,
        step,
        actor.inputs(),
        actor.actions
    );
    crate::run::atomic_write(file, &actor.onnx(task.action_bounds(), &doc))?;
    crate::say!("{doc}\nwrote {}", file.display());
    Ok(())
}

/// `vdfp-gpu export --policy`: the run's policy alone (the actor's
/// parameters), which `eval`, `act` and `export` read from a run folder that
/// has no checkpoint (see `checkpoint::POLICY_FILE`).
pub fn export_policy(run: &Path, file: &Path) -> Result<()> {
    let (dir, _) = crate::run::RunDir::open(run)?;
    let ckpt = crate::run::checkpoint::load(&dir.path)?;
    let kept = crate::run::checkpoint::save_policy(file, &ckpt)?;
    crate::say!("wrote {} ({kept} actor tensors, step {})", file.display(), ckpt.state.step);
    Ok(())
}

/// The subset of `onnx.proto` (ONNX IR 8) an MLP needs.
mod onnx {
    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ModelProto {
        #[prost(int64, tag = "1")]
        pub ir_version: i64,
        #[prost(string, tag = "2")]
        pub producer_name: String,
        #[prost(string, tag = "3")]
        pub producer_version: String,
        #[prost(string, tag = "6")]
        pub doc_string: String,
        #[prost(message, optional, tag = "7")]
        pub graph: Option<GraphProto>,
        #[prost(message, repeated, tag = "8")]
        pub opset_import: Vec<OperatorSetIdProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct OperatorSetIdProto {
        #[prost(string, tag = "1")]
        pub domain: String,
        #[prost(int64, tag = "2")]
        pub version: i64,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct GraphProto {
        #[prost(message, repeated, tag = "1")]
        pub node: Vec<NodeProto>,
        #[prost(string, tag = "2")]
        pub name: String,
        #[prost(message, repeated, tag = "5")]
        pub initializer: Vec<TensorProto>,
        #[prost(string, tag = "10")]
        pub doc_string: String,
        #[prost(message, repeated, tag = "11")]
        pub input: Vec<ValueInfoProto>,
        #[prost(message, repeated, tag = "12")]
        pub output: Vec<ValueInfoProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct NodeProto {
        #[prost(string, repeated, tag = "1")]
        pub input: Vec<String>,
        #[prost(string, repeated, tag = "2")]
        pub output: Vec<String>,
        #[prost(string, tag = "3")]
        pub name: String,
        #[prost(string, tag = "4")]
        pub op_type: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorProto {
        #[prost(int64, repeated, tag = "1")]
        pub dims: Vec<i64>,
        /// 1: FLOAT, 7: INT64.
        #[prost(int32, tag = "2")]
        pub data_type: i32,
        #[prost(float, repeated, tag = "4")]
        pub float_data: Vec<f32>,
        #[prost(int64, repeated, tag = "7")]
        pub int64_data: Vec<i64>,
        #[prost(string, tag = "8")]
        pub name: String,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct ValueInfoProto {
        #[prost(string, tag = "1")]
        pub name: String,
        #[prost(message, optional, tag = "2")]
        pub r#type: Option<TypeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TypeProto {
        #[prost(message, optional, tag = "1")]
        pub tensor_type: Option<TensorTypeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorTypeProto {
        #[prost(int32, tag = "1")]
        pub elem_type: i32,
        #[prost(message, optional, tag = "2")]
        pub shape: Option<TensorShapeProto>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct TensorShapeProto {
        #[prost(message, repeated, tag = "1")]
        pub dim: Vec<Dimension>,
    }

    #[derive(Clone, PartialEq, prost::Message)]
    pub struct Dimension {
        #[prost(int64, optional, tag = "1")]
        pub dim_value: Option<i64>,
        #[prost(string, optional, tag = "2")]
        pub dim_param: Option<String>,
    }
}
