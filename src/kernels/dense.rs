//! Dense layer: `Y[B, out] = act(X[B, in] W[in, out] + b[out])`, row-major,
//! weights stored input-major (`W[i, o]`, i.e. the transpose of PyTorch's
//! `Linear.weight`).
//!
//! Kernels: `linear/matmul` (forward, and both gradients through its
//! compile-time transposes) and `linear/activation_backward`. The bias
//! gradient is `reduce/sum_rows` of `dZ`.
//!
//! Backward, with `dZ = dY * act'(Y)`:
//!   `dX = dZ W^T`, `dW = X^T dZ`, `db = sum_b dZ`.

use crate::error::{Result, shape_error};
use crate::gpu::{Dispatch, Gpu, GpuTensor};
use crate::kernels::reduce;
use bytemuck::Zeroable;

/// Activation fused into the matmul epilogue.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
#[repr(u32)]
pub enum Activation {
    Identity = 0,
    Relu = 1,
    Tanh = 2,
    Sigmoid = 3,
}

impl Activation {
    pub const ALL: [Activation; 4] = [Activation::Identity, Activation::Relu, Activation::Tanh, Activation::Sigmoid];

    /// The activation itself.
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Activation::Identity => x,
            Activation::Relu => x.max(0.0),
            Activation::Tanh => libm::tanhf(x),
            Activation::Sigmoid => super::math::sigmoid(x),
        }
    }

    /// Its derivative written in terms of the output `y = act(x)`.
    pub fn derivative_from_output(self, y: f32) -> f32 {
        match self {
            Activation::Identity => 1.0,
            Activation::Relu => (y > 0.0) as u32 as f32,
            Activation::Tanh => 1.0 - y * y,
            Activation::Sigmoid => y * (1.0 - y),
        }
    }
}

/// `C[m, n] = op(A)[m, k] op(B)[k, n]`; a transposed operand is stored as the
/// transpose (`A` as `[k, m]`, `B` as `[n, k]`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MatmulShape {
    pub m: usize,
    pub n: usize,
    pub k: usize,
    pub trans_a: bool,
    pub trans_b: bool,
}

impl MatmulShape {
    pub fn new(m: usize, n: usize, k: usize) -> Self {
        MatmulShape { m, n, k, trans_a: false, trans_b: false }
    }

    /// Floating-point operations of one product (multiply and add).
    pub fn flops(&self) -> f64 {
        2.0 * self.m as f64 * self.n as f64 * self.k as f64
    }

    fn validate(&self, a: usize, b: usize, bias: Option<usize>, c: usize) -> Result<()> {
        let shapes = || format!("{self:?}, a {a}, b {b}, bias {bias:?}, c {c}");
        if self.m == 0 || self.n == 0 || self.k == 0 {
            return Err(shape_error("linear/matmul", "zero-sized dimension", shapes()));
        }
        if a != self.m * self.k || b != self.k * self.n || c != self.m * self.n || bias.is_some_and(|l| l != self.n) {
            return Err(shape_error("linear/matmul", "buffer lengths do not match m, n, k", shapes()));
        }
        Ok(())
    }
}

/// Workgroup side (8 x 8 invocations); each invocation computes a 4 x 4 tile
/// of C (8 x 8 in `linear/matmul_wide`).
const TILE: u32 = crate::gpu::shader::MATMUL_TILE;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MatmulParams {
    m: u32,
    n: u32,
    k: u32,
    act: u32,
    has_bias: u32,
    accumulate: u32,
    _pad: [u32; 2],
}

/// Whether `linear/matmul_vec4` serves `shape`: the dimensions it reads as
/// vec4s are multiples of 4 (the three layouts of a dense layer; both
/// operands transposed goes to the scalar kernel).
pub fn matmul_vec4_fits(shape: MatmulShape) -> bool {
    let four = |x: usize| x.is_multiple_of(4);
    match (shape.trans_a, shape.trans_b) {
        (false, false) => four(shape.k) && four(shape.n),
        (true, false) => four(shape.m) && four(shape.n),
        (false, true) => four(shape.k),
        (true, true) => false,
    }
}

/// Which matmul shader serves `shape`: `linear/matmul_wide` (8 x 8 tile) for
/// dense-forward products with at least 256 rows and columns (measured faster
/// on lavapipe there, and slower below: too few invocations),
/// `linear/matmul_vec4` where [`matmul_vec4_fits`], else `linear/matmul`.
pub fn matmul_kernel_for(shape: MatmulShape) -> &'static str {
    let forward = !shape.trans_a && !shape.trans_b;
    if forward && matmul_vec4_fits(shape) && shape.m >= 256 && shape.n >= 256 {
        "linear/matmul_wide"
    } else if matmul_vec4_fits(shape) {
        "linear/matmul_vec4"
    } else {
        "linear/matmul"
    }
}

/// GPU matmul with fused bias, activation and optional accumulation into `c`
/// (the shader [`matmul_kernel_for`] picks).
#[allow(clippy::too_many_arguments)]
pub fn matmul(
    gpu: &Gpu,
    a: &GpuTensor,
    b: &GpuTensor,
    bias: Option<&GpuTensor>,
    c: &GpuTensor,
    shape: MatmulShape,
    act: Activation,
    accumulate: bool,
) -> Result<Dispatch> {
    shape.validate(a.len, b.len, bias.map(|t| t.len), c.len)?;
    let name = matmul_kernel_for(shape);
    let defines = [
        ("TRANS_A", shape.trans_a.to_string()),
        ("TRANS_B", shape.trans_b.to_string()),
        ("TILE_X", TILE.to_string()),
        ("TILE_Y", TILE.to_string()),
    ];
    let kernel = gpu.kernel(name, &defines)?;
    let params = MatmulParams {
        m: shape.m as u32,
        n: shape.n as u32,
        k: shape.k as u32,
        act: act as u32,
        has_bias: bias.is_some() as u32,
        accumulate: accumulate as u32,
        _pad: [0; 2],
    };
    // Without a bias, `a` stands in for the unused binding (read-only twice is allowed).
    let bias = bias.unwrap_or(a);
    let per_group = if name == "linear/matmul_wide" { 8 } else { 4 } * TILE as usize;
    let groups = [shape.n.div_ceil(per_group) as u32, shape.m.div_ceil(per_group) as u32, 1];
    gpu.dispatch(&kernel, &params, &[a, b, bias, c], groups)
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct ActParams {
    len: u32,
    act: u32,
    _pad: [u32; 2],
}

/// GPU `dz = dy * act'(y)`.
pub fn activation_backward(
    gpu: &Gpu,
    y: &GpuTensor,
    dy: &GpuTensor,
    dz: &GpuTensor,
    act: Activation,
) -> Result<Dispatch> {
    if y.len != dy.len || y.len != dz.len {
        return Err(shape_error(
            "linear/activation_backward",
            "y, dy and dz differ in length",
            format!("{} {} {}", y.len, dy.len, dz.len),
        ));
    }
    let kernel = gpu.kernel("linear/activation_backward", &[])?;
    let params = ActParams { len: y.len as u32, act: act as u32, _pad: [0; 2] };
    gpu.dispatch(&kernel, &params, &[y, dy, dz], gpu.grid_1d(y.len, kernel.reflection.workgroup_size[0]))
}

/// One dense layer's backward pass as one dispatch (`linear/linear_backward`):
/// `dz = dy * act'(y)`, then any of `dw (+)= x^T dz`, `db (+)= scale *
/// sum_rows(dz)` and `dx (+)= dz w^T`. Which parts run is given by the
/// optional fields; the tensors of an absent part are not touched.
pub struct LinearBackward<'a> {
    pub rows: usize,
    pub inputs: usize,
    pub outputs: usize,
    /// The incoming gradient (the activation's output gradient, or dz itself
    /// when `activation` is `None`).
    pub dy: &'a GpuTensor,
    /// (y, dz, act): the activation's output, where dz is written, and the activation.
    pub activation: Option<(&'a GpuTensor, &'a GpuTensor, Activation)>,
    /// (x, dw, accumulate)
    pub weight_grad: Option<(&'a GpuTensor, &'a GpuTensor, bool)>,
    /// (db, scale, accumulate)
    pub bias_grad: Option<(&'a GpuTensor, f32, bool)>,
    /// (w, dx, accumulate)
    pub input_grad: Option<(&'a GpuTensor, &'a GpuTensor, bool)>,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct LinearBackwardParams {
    rows: u32,
    inputs: u32,
    outputs: u32,
    act: u32,
    flags: u32,
    dw_groups: u32,
    dx_groups: u32,
    dw_tiles_x: u32,
    dx_tiles_x: u32,
    db_scale: f32,
    _pad: [u32; 2],
}

/// GPU [`LinearBackward`]: one dispatch, its workgroups split by role.
pub fn linear_backward(gpu: &Gpu, lb: &LinearBackward) -> Result<Dispatch> {
    let (rows, inputs, outputs) = (lb.rows, lb.inputs, lb.outputs);
    let wrong = |what: &str, len: usize, want: usize| {
        shape_error(
            "linear/linear_backward",
            format!("{what} has {len} values, {want} expected"),
            format!("rows {rows} inputs {inputs} outputs {outputs}"),
        )
    };
    let expect =
        |what: &str, t: &GpuTensor, want: usize| if t.len == want { Ok(()) } else { Err(wrong(what, t.len, want)) };
    expect("dy", lb.dy, rows * outputs)?;
    if let Some((y, dz, _)) = lb.activation {
        expect("y", y, rows * outputs)?;
        expect("dz", dz, rows * outputs)?;
    }
    if let Some((x, dw, _)) = lb.weight_grad {
        expect("x", x, rows * inputs)?;
        expect("dw", dw, inputs * outputs)?;
    }
    if let Some((db, _, _)) = lb.bias_grad {
        expect("db", db, outputs)?;
    }
    if let Some((w, dx, _)) = lb.input_grad {
        expect("w", w, inputs * outputs)?;
        expect("dx", dx, rows * inputs)?;
    }
    let tiles = |n: usize| n.div_ceil(32) as u32;
    let dw_tiles_x = tiles(outputs);
    let dx_tiles_x = tiles(inputs);
    let dw_groups = if lb.weight_grad.is_some() { tiles(inputs) * dw_tiles_x } else { 0 };
    let dx_groups = if lb.input_grad.is_some() { tiles(rows) * dx_tiles_x } else { 0 };
    let columns = lb.bias_grad.is_some() || lb.activation.is_some();
    let column_groups = if columns { outputs.div_ceil(64) as u32 } else { 0 };
    let bit = |on: bool, b: u32| if on { 1u32 << b } else { 0 };
    let flags = bit(lb.weight_grad.is_some(), 0)
        | bit(lb.weight_grad.is_some_and(|w| w.2), 1)
        | bit(lb.bias_grad.is_some(), 2)
        | bit(lb.bias_grad.is_some_and(|b| b.2), 3)
        | bit(lb.input_grad.is_some(), 4)
        | bit(lb.input_grad.is_some_and(|d| d.2), 5)
        | bit(lb.activation.is_some(), 6);
    let params = LinearBackwardParams {
        rows: rows as u32,
        inputs: inputs as u32,
        outputs: outputs as u32,
        act: lb.activation.map_or(Activation::Identity, |a| a.2) as u32,
        flags,
        dw_groups,
        dx_groups,
        dw_tiles_x,
        dx_tiles_x,
        db_scale: lb.bias_grad.map_or(1.0, |b| b.1),
        _pad: [0; 2],
    };
    // An absent part's bindings stand in with dy (never written: its flag is off).
    let stand_in = lb.dy;
    let x = lb.weight_grad.map_or(stand_in, |w| w.0);
    let dw = lb.weight_grad.map_or(stand_in, |w| w.1);
    let w = lb.input_grad.map_or(stand_in, |d| d.0);
    let dx = lb.input_grad.map_or(stand_in, |d| d.1);
    let y = lb.activation.map_or(stand_in, |a| a.0);
    let dz = lb.activation.map_or(stand_in, |a| a.1);
    let db = lb.bias_grad.map_or(stand_in, |b| b.0);
    // Both widths multiples of 4: every row of x, w, y and dy starts on a vec4.
    let vec4 = inputs.is_multiple_of(4) && outputs.is_multiple_of(4);
    let kernel = gpu.kernel(if vec4 { "linear/linear_backward_vec4" } else { "linear/linear_backward" }, &[])?;
    gpu.dispatch(&kernel, &params, &[x, w, y, lb.dy, dw, db, dx, dz], [dw_groups + dx_groups + column_groups, 1, 1])
}

/// Most layers, rows and widths one `linear/mlp_forward` dispatch takes.
pub const MLP_FORWARD_MAX_LAYERS: usize = 4;
pub const MLP_FORWARD_MAX_ROWS: usize = 64;
pub const MLP_FORWARD_MAX_WIDTH: usize = 1024;

/// A chain of dense layers over a few rows as one dispatch
/// (`linear/mlp_forward`), each tensor bound on its own.
#[derive(Clone, Debug)]
pub struct MlpForward<'a> {
    pub rows: usize,
    pub x: &'a GpuTensor,
    pub layers: Vec<MlpLayer<'a>>,
    pub copy: Option<MlpCopy<'a>>,
}

/// One layer of an [`MlpForward`]: `c = act(input w + bias)`, `w` is `[k, n]`,
/// or `[n, k]` read transposed. The input is the previous layer's output
/// (the chain's `x` for the first), or the previous layer's own input for a
/// sibling (a second head on the same features).
#[derive(Clone, Copy, Debug)]
pub struct MlpLayer<'a> {
    pub w: &'a GpuTensor,
    pub bias: Option<&'a GpuTensor>,
    pub c: &'a GpuTensor,
    pub k: usize,
    pub n: usize,
    pub act: Activation,
    pub transposed: bool,
    pub sibling: bool,
}

/// The last layer's columns `src_col..src_col + cols` copied (or added) to
/// `dst[row * dst_stride + dst_col..]`.
#[derive(Clone, Copy, Debug)]
pub struct MlpCopy<'a> {
    pub cols: usize,
    pub src_col: usize,
    pub dst: &'a GpuTensor,
    pub dst_col: usize,
    pub dst_stride: usize,
    pub accumulate: bool,
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MlpLayerParams {
    k: u32,
    n: u32,
    act: u32,
    has_bias: u32,
    flags: u32,
    _pad: [u32; 3],
}

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct MlpForwardParams {
    rows: u32,
    layers: u32,
    copy_cols: u32,
    copy_src_col: u32,
    copy_dst_col: u32,
    copy_dst_stride: u32,
    copy_accumulate: u32,
    _pad: u32,
    layer: [MlpLayerParams; MLP_FORWARD_MAX_LAYERS],
}

/// GPU [`MlpForward`]: one workgroup per row.
pub fn mlp_forward(gpu: &Gpu, mlp: &MlpForward) -> Result<Dispatch> {
    let bad = |message: String| shape_error("linear/mlp_forward", message, format!("{mlp:?}"));
    let n_layers = mlp.layers.len();
    if n_layers == 0 || n_layers > MLP_FORWARD_MAX_LAYERS || mlp.rows == 0 || mlp.rows > MLP_FORWARD_MAX_ROWS {
        return Err(bad(format!("1 to {MLP_FORWARD_MAX_LAYERS} layers over 1 to {MLP_FORWARD_MAX_ROWS} rows")));
    }
    let holds = |t: &GpuTensor, len: usize| len <= t.len;
    let mut width = mlp.layers[0].k;
    // The width of the previous layer's input (a sibling's input).
    let mut input_width = None;
    if !holds(mlp.x, mlp.rows * width) || mlp.layers[0].sibling {
        return Err(bad("x shorter than [rows, k], or a sibling first layer".into()));
    }
    let mut layer = [MlpLayerParams::zeroed(); MLP_FORWARD_MAX_LAYERS];
    for (slot, l) in layer.iter_mut().zip(&mlp.layers) {
        let k_expected = if l.sibling { input_width.unwrap_or(0) } else { width };
        input_width = Some(k_expected);
        let widths_ok = l.k == k_expected && l.n <= MLP_FORWARD_MAX_WIDTH && l.k <= MLP_FORWARD_MAX_WIDTH;
        let sized = holds(l.w, l.k * l.n) && holds(l.c, mlp.rows * l.n) && l.bias.is_none_or(|b| holds(b, l.n));
        if !widths_ok || !sized {
            return Err(bad(format!("layer {l:?} does not chain or a tensor is too short")));
        }
        width = l.n;
        *slot = MlpLayerParams {
            k: l.k as u32,
            n: l.n as u32,
            act: l.act as u32,
            has_bias: l.bias.is_some() as u32,
            flags: l.transposed as u32 | (l.sibling as u32) << 1,
            _pad: [0; 3],
        };
    }
    if let Some(c) = mlp.copy
        && (c.src_col + c.cols > width || !holds(c.dst, (mlp.rows - 1) * c.dst_stride + c.dst_col + c.cols))
    {
        return Err(bad(format!("copy {c:?} outside the last layer or its destination")));
    }
    let last = mlp.layers[n_layers - 1];
    let (copy_cols, copy_src_col, copy_dst_col, copy_dst_stride, copy_accumulate, copy_dst) = match mlp.copy {
        Some(c) => (c.cols, c.src_col, c.dst_col, c.dst_stride, c.accumulate, c.dst),
        // No copy: the last output stands in for the destination, unwritten.
        None => (0, 0, 0, 0, false, last.c),
    };
    let params = MlpForwardParams {
        rows: mlp.rows as u32,
        layers: n_layers as u32,
        copy_cols: copy_cols as u32,
        copy_src_col: copy_src_col as u32,
        copy_dst_col: copy_dst_col as u32,
        copy_dst_stride: copy_dst_stride as u32,
        copy_accumulate: copy_accumulate as u32,
        _pad: 0,
        layer,
    };
    // Unused layer slots bind the first layer's tensors, and a missing bias
    // its layer's weights: the kernel reads neither.
    let mut buffers = vec![mlp.x];
    for i in 0..MLP_FORWARD_MAX_LAYERS {
        let l = mlp.layers.get(i).unwrap_or(&mlp.layers[0]);
        buffers.extend([l.w, l.bias.unwrap_or(l.w), l.c]);
    }
    buffers.push(copy_dst);
    let wg = mlp_forward_workgroup(mlp.rows);
    let kernel = gpu.kernel("linear/mlp_forward", &[("WG", wg.to_string())])?;
    gpu.dispatch(&kernel, &params, &buffers, [mlp.rows as u32, 1, 1])
}

/// Rows up to which a forward chain gets [`MLP_FORWARD_WIDE_WG`] invocations per row.
pub const MLP_FORWARD_WIDE_ROWS: usize = 16;
/// Invocations per row of a chain over a few rows; a batch gets 64.
pub const MLP_FORWARD_WIDE_WG: u32 = 256;

/// Invocations per row (the workgroup) of `linear/mlp_forward` over `rows`
/// rows. The chain's layers depend on each other, so a row stays in one
/// workgroup; what varies is how many invocations share its outputs. A
/// batch (VDFP's 64 rows) fills 64 workgroups of 64, plenty for a GPU's
/// cores; a policy's act (one row) or an evaluation's states (up to 10)
/// would leave most of a GPU idle with 64, and each invocation of the
/// actor's 400-to-300 layer would do 5 outputs of 400 multiply-adds where
/// 256 invocations do 2.
pub fn mlp_forward_workgroup(rows: usize) -> u32 {
    if rows <= MLP_FORWARD_WIDE_ROWS { MLP_FORWARD_WIDE_WG } else { 64 }
}

/// Two dense layers with identity activation and their pairwise product
/// `sigmoid(ca) * relu(cb)` as one dispatch (`linear/pairwise_layers`), each
/// tensor bound on its own; each layer is (x, w, bias, c, k).
#[derive(Clone, Copy, Debug)]
pub struct PairwiseLayers<'a> {
    pub rows: usize,
    pub n: usize,
    pub a: PairwiseLayer<'a>,
    pub b: PairwiseLayer<'a>,
    pub out: &'a GpuTensor,
}

/// (x, w, bias, c, k) of one layer of [`PairwiseLayers`].
pub type PairwiseLayer<'a> = (&'a GpuTensor, &'a GpuTensor, Option<&'a GpuTensor>, &'a GpuTensor, usize);

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct PairwiseLayersParams {
    rows: u32,
    n: u32,
    ka: u32,
    kb: u32,
    has_bias: u32,
    _pad: [u32; 3],
}

/// GPU [`PairwiseLayers`].
pub fn pairwise_layers(gpu: &Gpu, p: &PairwiseLayers) -> Result<Dispatch> {
    let (rows, n) = (p.rows, p.n);
    let layer_fits = |(x, w, bias, c, k): PairwiseLayer| {
        x.len == rows * k && w.len == k * n && bias.is_none_or(|b| b.len == n) && c.len == rows * n && k > 0
    };
    if rows == 0 || n == 0 || !layer_fits(p.a) || !layer_fits(p.b) || p.out.len != rows * n {
        return Err(shape_error("linear/pairwise_layers", "tensors of the layers' shapes", format!("{p:?}")));
    }
    let params = PairwiseLayersParams {
        rows: rows as u32,
        n: n as u32,
        ka: p.a.4 as u32,
        kb: p.b.4 as u32,
        has_bias: p.a.2.is_some() as u32 | (p.b.2.is_some() as u32) << 1,
        _pad: [0; 3],
    };
    // A missing bias binds the layer's weights, which the kernel then does not read.
    let (xa, wa, ba, ca, _) = p.a;
    let (xb, wb, bb, cb, _) = p.b;
    let buffers = [xa, wa, ba.unwrap_or(wa), xb, wb, bb.unwrap_or(wb), ca, cb, p.out];
    // Every width a multiple of 4 (and every view 256-byte aligned): the vec4 kernel.
    if n.is_multiple_of(4) && p.a.4.is_multiple_of(4) && p.b.4.is_multiple_of(4) {
        let kernel = gpu.kernel("linear/pairwise_layers_vec4", &[])?;
        return gpu.dispatch(&kernel, &params, &buffers, [(n / 4).div_ceil(8) as u32, rows.div_ceil(32) as u32, 1]);
    }
    let kernel = gpu.kernel("linear/pairwise_layers", &[])?;
    gpu.dispatch(&kernel, &params, &buffers, [n.div_ceil(32) as u32, rows.div_ceil(32) as u32, 1])
}

/// Shapes of one dense layer.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DenseShape {
    pub batch: usize,
    pub inputs: usize,
    pub outputs: usize,
}

impl DenseShape {
    fn forward(&self) -> MatmulShape {
        MatmulShape::new(self.batch, self.outputs, self.inputs)
    }
    fn grad_input(&self) -> MatmulShape {
        MatmulShape { m: self.batch, n: self.inputs, k: self.outputs, trans_a: false, trans_b: true }
    }
    fn grad_weight(&self) -> MatmulShape {
        MatmulShape { m: self.inputs, n: self.outputs, k: self.batch, trans_a: true, trans_b: false }
    }
}

/// Buffers of a dense layer's backward pass.
pub struct DenseGrads<'a> {
    /// Gradient w.r.t. the pre-activation (scratch, `[batch, outputs]`).
    pub dz: &'a GpuTensor,
    pub dw: &'a GpuTensor,
    pub db: &'a GpuTensor,
    /// Input gradient, if wanted, and whether to add to what is there.
    pub dx: Option<(&'a GpuTensor, bool)>,
}

/// GPU forward pass of a dense layer.
pub fn dense_forward(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    b: &GpuTensor,
    y: &GpuTensor,
    shape: DenseShape,
    act: Activation,
) -> Result<Dispatch> {
    matmul(gpu, x, w, Some(b), y, shape.forward(), act, false)
}

/// GPU backward pass of a dense layer: the dispatches, in order.
#[allow(clippy::too_many_arguments)]
pub fn dense_backward(
    gpu: &Gpu,
    x: &GpuTensor,
    w: &GpuTensor,
    y: &GpuTensor,
    dy: &GpuTensor,
    grads: DenseGrads<'_>,
    shape: DenseShape,
    act: Activation,
) -> Result<Vec<Dispatch>> {
    let mut out = Vec::with_capacity(4);
    // With the identity, dZ is dY itself: skip the elementwise pass.
    let dz = if act == Activation::Identity {
        dy
    } else {
        out.push(activation_backward(gpu, y, dy, grads.dz, act)?);
        grads.dz
    };
    out.push(matmul(gpu, x, dz, None, grads.dw, shape.grad_weight(), Activation::Identity, false)?);
    out.push(reduce::sum_rows(gpu, dz, grads.db, shape.batch, shape.outputs, 1.0, false)?);
    if let Some((dx, accumulate)) = grads.dx {
        out.push(matmul(gpu, dz, w, None, dx, shape.grad_input(), Activation::Identity, accumulate)?);
    }
    Ok(out)
}

/// CPU twins.
pub mod cpu {
    use super::*;
    use crate::kernels::gemm::{Strided, gemm};
    use crate::kernels::simd::simd_twin;
    use rayon::prelude::*;

    /// Twin of `linear/matmul`, on the fixed-order [`gemm`](crate::kernels::gemm).
    #[allow(clippy::too_many_arguments)]
    pub fn matmul(
        a: &[f32],
        b: &[f32],
        bias: Option<&[f32]>,
        c: &mut [f32],
        shape: MatmulShape,
        act: Activation,
        accumulate: bool,
    ) -> Result<()> {
        shape.validate(a.len(), b.len(), bias.map(<[f32]>::len), c.len())?;
        let MatmulShape { m, n, k, trans_a, trans_b } = shape;
        let (lhs_rs, lhs_cs) = if trans_a { (1, m) } else { (k, 1) };
        let (rhs_rs, rhs_cs) = if trans_b { (1, k) } else { (n, 1) };
        let rhs = Strided { data: b, rs: rhs_rs, cs: rhs_cs };
        // Large products are split by output rows across the rayon pool. The
        // split changes no bits (each output is one fixed-order sum); a part
        // needs enough rows to pay for packing its own copy of B: at VDFP's
        // shapes one thread is faster than two.
        const MIN_ROWS_PER_PART: usize = 512;
        let threads = rayon::current_num_threads();
        let parts = if shape.flops() > 1e6 && m >= MIN_ROWS_PER_PART * threads { threads } else { 1 };
        let rows_per_part = m.div_ceil(parts);
        let product = |dst: &mut [f32], read_dst: bool| {
            let part_product = |(part, dst): (usize, &mut [f32])| {
                let r0 = part * rows_per_part;
                let rows = dst.len() / n;
                let lhs = Strided { data: &a[r0 * lhs_rs..], rs: lhs_rs, cs: lhs_cs };
                gemm(rows, n, k, lhs, rhs, dst, read_dst);
            };
            // One part runs here: a rayon call would cost a thread hand-off.
            if parts == 1 {
                part_product((0, dst));
            } else {
                dst.par_chunks_mut(rows_per_part * n).enumerate().for_each(part_product);
            }
        };
        if act == Activation::Identity && bias.is_none() {
            product(c, accumulate);
            return Ok(());
        }
        if !accumulate {
            // The product lands in `c`; bias and activation are applied in place.
            product(c, false);
            bias_activation_in_place(c, bias, n, act);
            return Ok(());
        }
        // Accumulating with an epilogue: the product goes to a scratch buffer first.
        let mut scratch = vec![0.0f32; m * n];
        product(&mut scratch, false);
        for (row, out_row) in scratch.chunks_exact(n).zip(c.chunks_exact_mut(n)) {
            for (j, (&v, out)) in row.iter().zip(out_row.iter_mut()).enumerate() {
                *out += act.apply(v + bias.map_or(0.0, |b| b[j]));
            }
        }
        Ok(())
    }

    simd_twin! {
        /// Twin of `linear/activation_backward`.
        pub fn activation_backward(y: &[f32], dy: &[f32], dz: &mut [f32], act: Activation) {
            for ((z, &o), &g) in dz.iter_mut().zip(y).zip(dy) {
                *z = g * act.derivative_from_output(o);
            }
        }
    }

    simd_twin! {
        /// `c = act(c + bias)` row by row, `n` values per row.
        fn bias_activation_in_place(c: &mut [f32], bias: Option<&[f32]>, n: usize, act: Activation) {
            for row in c.chunks_exact_mut(n) {
                match bias {
                    Some(b) => row.iter_mut().zip(b).for_each(|(out, &bj)| *out = act.apply(*out + bj)),
                    // + 0.0 as with a bias of zeros (it turns -0.0 into +0.0).
                    None => row.iter_mut().for_each(|out| *out = act.apply(*out + 0.0)),
                }
            }
        }
    }

    /// Dense forward.
    pub fn dense_forward(
        x: &[f32],
        w: &[f32],
        b: &[f32],
        y: &mut [f32],
        shape: DenseShape,
        act: Activation,
    ) -> Result<()> {
        matmul(x, w, Some(b), y, shape.forward(), act, false)
    }

    /// Dense backward; `dx` is written (or added to) when given.
    #[allow(clippy::too_many_arguments)]
    pub fn dense_backward(
        x: &[f32],
        w: &[f32],
        y: &[f32],
        dy: &[f32],
        dw: &mut [f32],
        db: &mut [f32],
        dx: Option<(&mut [f32], bool)>,
        shape: DenseShape,
        act: Activation,
    ) -> Result<()> {
        let mut dz = vec![0.0; dy.len()];
        activation_backward(y, dy, &mut dz, act);
        matmul(x, &dz, None, dw, shape.grad_weight(), Activation::Identity, false)?;
        crate::kernels::reduce::cpu::sum_rows(&dz, db, shape.batch, shape.outputs, 1.0, false);
        if let Some((dx, accumulate)) = dx {
            matmul(&dz, w, None, dx, shape.grad_input(), Activation::Identity, accumulate)?;
        }
        Ok(())
    }
}
