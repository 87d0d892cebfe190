//! Layers built from graph ops, and parameter sets that one Adam op updates.
//!
//! A [`ParamSet`] allocates its parameters in one contiguous run of the arena,
//! then its gradients, first and second moments in runs of the same layout,
//! so one `optim/adam` op covers the whole set (alignment padding between
//! tensors is zero in all four runs and stays zero).

use rand::SeedableRng;
use rand::rngs::StdRng;

use super::graph::{Graph, Op, Program, T};
use crate::kernels::conv::ConvBank;
use crate::kernels::dense::{Activation, MatmulShape};
use crate::kernels::optim::AdamConfig;

/// How a parameter starts.
#[derive(Clone, Debug, PartialEq)]
pub enum Init {
    /// Normal with mean 0 and this standard deviation.
    Normal {
        std: f64,
    },
    /// Uniform on [-bound, bound].
    Uniform {
        bound: f64,
    },
    /// Uniform on [-1/sqrt(fan_in), 1/sqrt(fan_in)]: PyTorch's `nn.Linear`
    /// default for weights and biases (what TD3's and SAC's reference code use).
    TorchUniform {
        fan_in: usize,
    },
    /// Consecutive runs of one tensor, each `(length, init)`: a conv bank
    /// whose filter groups have different fans.
    Runs(Vec<(usize, Init)>),
    Zeros,
}

impl Init {
    /// `len` values drawn from `rng` (runs in order, so one seed gives one tensor).
    fn sample(&self, len: usize, rng: &mut StdRng) -> Vec<f32> {
        match self {
            Init::Zeros => vec![0.0; len],
            Init::TorchUniform { fan_in } => Init::Uniform { bound: (1.0 / *fan_in as f64).sqrt() }.sample(len, rng),
            Init::Uniform { bound } => (0..len).map(|_| rand::Rng::random_range(rng, -bound..*bound) as f32).collect(),
            Init::Normal { std } => (0..len).map(|_| (std * crate::kernels::rng::host_normal(rng)) as f32).collect(),
            Init::Runs(runs) => {
                assert_eq!(runs.iter().map(|(n, _)| n).sum::<usize>(), len, "the runs cover the tensor");
                runs.iter().flat_map(|(n, init)| init.sample(*n, rng)).collect()
            }
        }
    }
}

/// How [`ParamSetBuilder::dense`] (and the VDFP conv bank) initialise a layer.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum InitScheme {
    /// The VDFP authors' code: dense weights normal with standard deviation
    /// `sqrt(1 / fan_in)` (`random_normal_initializer(stddev=np.sqrt(1 / fan_in))`),
    /// conv kernels TensorFlow's default Glorot uniform, biases zero.
    Authors,
    /// Dense and conv weights normal with standard deviation `1 / fan_in`
    /// (the conv's fan taken as the feature width), biases zero: a misreading
    /// of the authors' N(0, 1/fan_in) that some recorded runs used
    /// (`vdfp.weight_init = "std_inv_fan_in"`). Actions start near 0.
    StdInvFanIn,
    /// Weights and biases [`Init::TorchUniform`] (conv: PyTorch's `Conv2d` default, the same bound over `height * features`).
    Torch,
}

impl InitScheme {
    /// The initialiser of a dense weight with `fan_in` inputs per output.
    pub fn weight(self, fan_in: usize) -> Init {
        match self {
            InitScheme::Authors => Init::Normal { std: (1.0 / fan_in as f64).sqrt() },
            InitScheme::StdInvFanIn => Init::Normal { std: 1.0 / fan_in as f64 },
            InitScheme::Torch => Init::TorchUniform { fan_in },
        }
    }

    /// The initialiser of the bias of a dense layer with `fan_in` inputs.
    pub fn bias(self, fan_in: usize) -> Init {
        match self {
            InitScheme::Authors | InitScheme::StdInvFanIn => Init::Zeros,
            InitScheme::Torch => Init::TorchUniform { fan_in },
        }
    }

    /// The initialiser of a conv bank's weights (stored group after group of
    /// same-height filters, each `height x features`).
    pub fn conv_weights(self, bank: &ConvBank) -> Init {
        match self {
            // Glorot uniform over a [h, features, 1, n] kernel: fan_in h*features, fan_out h*features*n.
            InitScheme::Authors => per_conv_group(bank, |fan_in, n| {
                (n * fan_in, Init::Uniform { bound: (6.0 / (fan_in + fan_in * n) as f64).sqrt() })
            }),
            // One normal over the whole bank, its fan taken as the feature width.
            InitScheme::StdInvFanIn => Init::Normal { std: 1.0 / bank.features as f64 },
            InitScheme::Torch => per_conv_group(bank, |fan_in, n| (n * fan_in, Init::TorchUniform { fan_in })),
        }
    }

    /// The initialiser of a conv bank's biases (one per filter).
    pub fn conv_bias(self, bank: &ConvBank) -> Init {
        match self {
            InitScheme::Authors | InitScheme::StdInvFanIn => Init::Zeros,
            InitScheme::Torch => per_conv_group(bank, |fan_in, n| (n, Init::TorchUniform { fan_in })),
        }
    }
}

/// One run per group of same-height filters of `bank`, in storage order:
/// `run(fan_in, count)` gives the group's length and initialiser, where a
/// filter's fan-in is `height x features`.
fn per_conv_group(bank: &ConvBank, run: impl Fn(usize, usize) -> (usize, Init)) -> Init {
    Init::Runs(bank.heights.iter().zip(&bank.counts).map(|(&h, &n)| run(h * bank.features, n)).collect())
}

/// One parameter tensor of a set: its full name, its shape (what a
/// checkpoint records; row-major) and how it starts.
#[derive(Clone, Debug)]
struct ParamSpec {
    name: String,
    shape: Vec<usize>,
    init: Init,
}

impl ParamSpec {
    fn len(&self) -> usize {
        self.shape.iter().product()
    }
}

/// Parameter sets under construction: names, shapes and initialisers.
#[derive(Clone, Debug)]
pub struct ParamSetBuilder {
    name: &'static str,
    specs: Vec<ParamSpec>,
    scheme: InitScheme,
}

/// Index of a dense layer inside a [`ParamSetBuilder`].
#[derive(Clone, Copy, Debug)]
pub struct DenseIndex {
    weight: usize,
    inputs: usize,
    outputs: usize,
}

impl DenseIndex {
    /// The index of the layer's first parameter (its weight) in the set.
    pub fn first_param(&self) -> usize {
        self.weight
    }
}

/// Index of a raw parameter inside a [`ParamSetBuilder`].
#[derive(Clone, Copy, Debug)]
pub struct ParamIndex(usize);

impl ParamSetBuilder {
    /// A set whose dense layers start [`InitScheme::Authors`] (the VDFP
    /// authors' code, for its baselines too; sets of raw parameters name their own).
    pub fn new(name: &'static str) -> Self {
        ParamSetBuilder { name, specs: Vec::new(), scheme: InitScheme::Authors }
    }

    /// The same, initialising dense layers with `scheme`.
    pub fn with_init(name: &'static str, scheme: InitScheme) -> Self {
        ParamSetBuilder { name, specs: Vec::new(), scheme }
    }

    /// A raw parameter tensor of `len` values (recorded as 1-D).
    pub fn param(&mut self, name: &str, len: usize, init: Init) -> ParamIndex {
        self.param_shaped(name, &[len], init)
    }

    /// A raw parameter tensor of `shape` (row-major).
    pub fn param_shaped(&mut self, name: &str, shape: &[usize], init: Init) -> ParamIndex {
        self.specs.push(ParamSpec { name: format!("{}.{name}", self.name), shape: shape.to_vec(), init });
        ParamIndex(self.specs.len() - 1)
    }

    /// A dense layer `inputs -> outputs`: weight `[inputs, outputs]`, bias `[outputs]`.
    pub fn dense(&mut self, name: &str, inputs: usize, outputs: usize) -> DenseIndex {
        let (wi, bi) = (self.scheme.weight(inputs), self.scheme.bias(inputs));
        let w = self.param_shaped(&format!("{name}.weight"), &[inputs, outputs], wi);
        self.param(&format!("{name}.bias"), outputs, bi);
        DenseIndex { weight: w.0, inputs, outputs }
    }

    /// Lays the set out in the graph.
    pub fn allocate(self, graph: &mut Graph, adam: AdamConfig) -> ParamSet {
        let tensors = |graph: &mut Graph, suffix: &str| -> Vec<T> {
            self.specs.iter().map(|s| graph.tensor(format!("{}{suffix}", s.name), s.len())).collect()
        };
        let params = tensors(graph, "");
        let grads = tensors(graph, ".grad");
        let m = tensors(graph, ".adam_m");
        let v = tensors(graph, ".adam_v");
        let mut span = |ts: &[T]| graph.bind_together(Graph::span(ts[0], *ts.last().unwrap()));
        let (span_param, span_grad, span_m, span_v) = (span(&params), span(&grads), span(&m), span(&v));
        ParamSet {
            name: self.name,
            specs: self.specs,
            span_param,
            span_grad,
            span_m,
            span_v,
            params,
            grads,
            adam,
            counter_slot: graph.counter(),
        }
    }
}

/// A network's parameters, their gradients and Adam state.
#[derive(Clone, Debug)]
pub struct ParamSet {
    pub name: &'static str,
    specs: Vec<ParamSpec>,
    pub params: Vec<T>,
    pub grads: Vec<T>,
    pub span_param: T,
    pub span_grad: T,
    pub span_m: T,
    pub span_v: T,
    pub adam: AdamConfig,
    /// Adam's step counter.
    pub counter_slot: u32,
}

impl ParamSet {
    /// The allocated dense layer.
    pub fn dense(&self, index: DenseIndex) -> Dense {
        Dense {
            w: self.params[index.weight],
            b: self.params[index.weight + 1],
            dw: self.grads[index.weight],
            db: self.grads[index.weight + 1],
            inputs: index.inputs,
            outputs: index.outputs,
        }
    }

    /// The allocated dense layers, in order (a network's layers).
    pub fn dense_layers(&self, indices: &[DenseIndex]) -> Vec<Dense> {
        indices.iter().map(|&i| self.dense(i)).collect()
    }

    pub fn param(&self, index: ParamIndex) -> (T, T) {
        (self.params[index.0], self.grads[index.0])
    }

    /// (name, shape, tensor) of every parameter, for checkpoints.
    pub fn named_params(&self) -> impl Iterator<Item = (&str, &[usize], T)> {
        self.specs.iter().zip(&self.params).map(|(s, &t)| (s.name.as_str(), s.shape.as_slice(), t))
    }

    /// Initial values of every parameter, drawn from `seed`.
    pub fn initial_values(&self, seed: u64) -> Vec<(T, Vec<f32>)> {
        let mut rng = StdRng::seed_from_u64(seed);
        self.specs
            .iter()
            .zip(&self.params)
            .map(|(spec, &t)| {
                let values = spec.init.sample(spec.len(), &mut rng);
                (t, values)
            })
            .collect()
    }

    /// Zeroes all gradients (needed when several backward passes accumulate).
    pub fn zero_grads(&self, program: &mut Program) {
        program.push(Op::Fill { out: self.span_grad, value: 0.0 });
    }

    /// Bumps the step count and applies Adam to the whole set.
    pub fn adam_step(&self, program: &mut Program) {
        self.adam_step_in_parts(program, &[]);
    }

    /// Bumps the step count and applies Adam as one op per part: the
    /// parameters from index 0, and from each of `part_starts` (ascending
    /// parameter indices) on; the last part first. Adam is elementwise, so
    /// the result is the same as one op, and a program's later ops that read
    /// one part wait only for that part's op.
    pub fn adam_step_in_parts(&self, program: &mut Program, part_starts: &[usize]) {
        let parts: Vec<(usize, f32)> = part_starts.iter().map(|&start| (start, 1.0)).collect();
        self.adam_step_in_parts_at_rates(program, &parts);
    }

    /// [`adam_step_in_parts`](Self::adam_step_in_parts), each part from its
    /// start on at its own multiple of the set's learning rate (the first
    /// part, from index 0, at the set's own): a parameter that should adapt
    /// faster than its network (PPO's log std) without a set of its own.
    pub fn adam_step_in_parts_at_rates(&self, program: &mut Program, parts: &[(usize, f32)]) {
        program.push(Op::CounterIncrement { slot: self.counter_slot });
        let mut bounds = vec![0];
        bounds.extend(parts.iter().map(|&(start, _)| start));
        bounds.push(self.params.len());
        let rates: Vec<f32> = std::iter::once(1.0).chain(parts.iter().map(|&(_, rate)| rate)).collect();
        for (part, rate) in bounds.windows(2).zip(&rates).rev() {
            let param = Graph::span(self.params[part[0]], self.params[part[1] - 1]);
            // The moments are laid out as the parameters are, from their own span's start.
            let moment = |span: T| T { offset: span.offset + (param.offset - self.span_param.offset), len: param.len };
            let grad = Graph::span(self.grads[part[0]], self.grads[part[1] - 1]);
            program.push(Op::Adam {
                counter_slot: self.counter_slot,
                grad,
                param,
                m: moment(self.span_m),
                v: moment(self.span_v),
                cfg: AdamConfig { lr: self.adam.lr * rate, ..self.adam },
            });
        }
    }

    /// Number of trainable values.
    pub fn parameter_count(&self) -> usize {
        self.specs.iter().map(ParamSpec::len).sum()
    }
}

/// A dense layer's tensors: `y = act(x W + b)`, `W` stored `[inputs, outputs]`.
#[derive(Clone, Copy, Debug)]
pub struct Dense {
    pub w: T,
    pub b: T,
    pub dw: T,
    pub db: T,
    pub inputs: usize,
    pub outputs: usize,
}

impl Dense {
    pub fn forward(&self, p: &mut Program, x: T, y: T, batch: usize, act: Activation) {
        p.push(Op::Matmul {
            a: x,
            b: self.w,
            bias: Some(self.b),
            c: y,
            shape: MatmulShape::new(batch, self.outputs, self.inputs),
            act,
            accumulate: false,
        });
    }
}

/// A multilayer perceptron `inputs -> hidden... -> outputs`: ReLU hidden
/// layers named `hidden{i}`, an output layer named `out` (its activation is
/// the caller's: tanh for deterministic actors, identity for critics and
/// Gaussian heads).
pub fn mlp_builder(
    name: &'static str,
    inputs: usize,
    outputs: usize,
    hidden: &[usize],
    scheme: InitScheme,
) -> (ParamSetBuilder, Vec<DenseIndex>) {
    let mut bld = ParamSetBuilder::with_init(name, scheme);
    let mut idx = Vec::new();
    let mut w = inputs;
    for (i, &h) in hidden.iter().enumerate() {
        idx.push(bld.dense(&format!("hidden{i}"), w, h));
        w = h;
    }
    idx.push(bld.dense("out", w, outputs));
    (bld, idx)
}

fn mlp_activation(i: usize, n: usize, out: Activation) -> Activation {
    if i + 1 == n { out } else { Activation::Relu }
}

/// Forward pass of an [`mlp_builder`] network: `acts[i]` is layer i's output.
pub fn mlp_forward(p: &mut Program, layers: &[Dense], x: T, acts: &[T], b: usize, out: Activation) {
    let mut input = x;
    for (i, (l, &y)) in layers.iter().zip(acts).enumerate() {
        l.forward(p, input, y, b, mlp_activation(i, layers.len(), out));
        input = y;
    }
}

/// The deterministic actor of VDFP, DDPG and TD3, `s -> hidden... -> a`: an
/// [`mlp_builder`] network with a tanh output.
pub fn actor_builder(
    name: &'static str,
    obs: usize,
    act: usize,
    hidden: &[usize],
    scheme: InitScheme,
) -> (ParamSetBuilder, Vec<DenseIndex>) {
    mlp_builder(name, obs, act, hidden, scheme)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::cpu_executor::CpuExecutor;
    use crate::nn::executor::Executor;

    /// Each scheme draws weights at its stated scale and biases as stated:
    /// `authors` (std sqrt(1/fan_in)) and `std_inv_fan_in` (std 1/fan_in)
    /// differ by sqrt(fan_in); a conv bank's groups each get their own bound.
    #[test]
    fn init_schemes_draw_at_their_stated_scale() {
        let rms = |v: &[f32]| (v.iter().map(|&x| (x as f64).powi(2)).sum::<f64>() / v.len() as f64).sqrt();
        let close = |got: f64, want: f64, what: &str| {
            assert!((got / want - 1.0).abs() < 0.04, "{what}: rms {got} against {want}")
        };
        let draw = |init: Init, len: usize| {
            let mut b = ParamSetBuilder::new("net");
            b.param("p", len, init);
            b.allocate(&mut Graph::new(), AdamConfig::with_lr(0.01)).initial_values(7).remove(0).1
        };
        for (scheme, std) in [(InitScheme::Authors, 1.0 / 8.0), (InitScheme::StdInvFanIn, 1.0 / 64.0)] {
            close(rms(&draw(scheme.weight(64), 32_000)), std, &format!("{scheme:?} weight"));
            assert!(draw(scheme.bias(64), 50).iter().all(|&x| x == 0.0), "{scheme:?}: biases start at zero");
        }
        let torch = draw(InitScheme::Torch.weight(64), 32_000);
        assert!(torch.iter().all(|&x| x.abs() <= 1.0 / 8.0));
        close(rms(&torch), 1.0 / 8.0 / 3f64.sqrt(), "torch weight");

        // A bank of 3 filters of height 1 and 2 of height 4 over 10 features,
        // drawn large enough to measure: Glorot's bound sqrt(6 / (h f (1 + n))) per group.
        let (groups, features) = ([(1, 3), (4, 2)], 10);
        let bank = ConvBank { heights: vec![1, 4], counts: vec![3, 2], time: 64, features };
        let Init::Runs(runs) = InitScheme::Authors.conv_weights(&bank) else { panic!("per-group runs") };
        assert_eq!(runs.iter().map(|r| r.0).collect::<Vec<_>>(), [30, 80]);
        for ((_, init), (h, n)) in runs.into_iter().zip(groups) {
            let bound = (6.0 / (h * features * (1 + n)) as f64).sqrt();
            assert_eq!(init, Init::Uniform { bound });
            close(rms(&draw(init, 40_000)), bound / 3f64.sqrt(), "glorot group");
        }
        let values = draw(InitScheme::Authors.conv_weights(&bank), 110);
        assert!(
            values[..30].iter().all(|&x| x.abs() <= 0.15f32.sqrt() + 1e-6)
                && values[30..].iter().all(|&x| x.abs() <= 0.05f32.sqrt() + 1e-6)
        );
        assert!(draw(InitScheme::Authors.conv_bias(&bank), 5).iter().all(|&x| x == 0.0));
    }

    /// Adam in parts touches every parameter and moment exactly as one op
    /// over the set does (odd sizes, so the parts have alignment gaps).
    #[test]
    fn adam_in_parts_gives_the_same_bits_as_one_op() {
        let run = |parts: &[usize]| {
            let mut g = Graph::new();
            let mut b = ParamSetBuilder::new("net");
            b.dense("a", 3, 5);
            b.dense("b", 5, 7);
            b.param("c", 11, Init::Zeros);
            let set = b.allocate(&mut g, AdamConfig::with_lr(0.01));
            let mut step = Program::new("step");
            set.adam_step_in_parts(&mut step, parts);
            let mut exec = CpuExecutor::new(&g);
            for (k, (&p, &d)) in set.params.iter().zip(&set.grads).enumerate() {
                exec.upload(p, &(0..p.len).map(|i| (i as f32 * 0.3 + k as f32).sin()).collect::<Vec<_>>()).unwrap();
                exec.upload(d, &(0..d.len).map(|i| (i as f32 * 0.7 - k as f32).cos()).collect::<Vec<_>>()).unwrap();
            }
            for _ in 0..3 {
                exec.run(&step).unwrap();
            }
            [set.span_param, set.span_m, set.span_v].map(|t| exec.download(t).unwrap())
        };
        let whole = run(&[]);
        assert!(whole[1].iter().any(|&m| m != 0.0), "the moments moved");
        for parts in [&[2][..], &[1, 4], &[1, 2, 3, 4]] {
            let split = run(parts);
            for (x, y) in whole.iter().zip(&split) {
                assert!(x.iter().zip(y).all(|(p, q)| p.to_bits() == q.to_bits()), "parts {parts:?} differ");
            }
        }
    }
}
