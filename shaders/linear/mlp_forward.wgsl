// A chain of dense layers over a few rows in one dispatch, replacing one
// linear/matmul per layer (and an optional column copy of the last layer's
// output), as a policy's forward pass for one state is (see `nn::fusion`):
//   h_0 = x,  h_l = act_l(in_l W_l + bias_l)  (each h_l written, as its matmul does),
//   dst[r, dst_col + j] (+)= h_L[r, src_col + j]  for j < copy_cols.
// A layer's input in_l is h_{l-1}, or h_{l-2} for a sibling layer (a second
// head on the same input, as a Gaussian's mean and log-sigma are). W_l is
// [k, n], or [n, k] read transposed (an input-gradient chain, dx = dy W^T).
// One workgroup per row: the row's activations stay in workgroup memory
// between layers, and the layers run one after another inside the dispatch
// (a barrier between them), which for a batch of rows costs less than a
// dispatch and a barrier per layer. WG invocations share a row's outputs:
// 64 for a batch, 256 for a few rows (a policy's act), so that a GPU spreads
// a lone row over more lanes (`kernels::dense::mlp_forward_workgroup`).
// Every tensor has its own binding (common/mlp_layer.wgsl holds one layer
// slot's).
struct Layer {
    k: u32, n: u32,
    act: u32,        // 0 identity, 1 ReLU, 2 tanh, 3 sigmoid
    has_bias: u32,
    flags: u32,      // bit 0: W transposed, bit 1: sibling (reads the previous layer's input)
    _p0: u32, _p1: u32, _p2: u32,
}
struct Params {
    rows: u32, layers: u32,
    copy_cols: u32,          // 0: no copy
    copy_src_col: u32, copy_dst_col: u32, copy_dst_stride: u32, copy_accumulate: u32, _p0: u32,
    layer: array<Layer, 4>,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(14) var<storage, read_write> copy_dst: array<f32>;

const WG: u32 = {{WG}}u;
var<workgroup> cur: array<f32, 1024>;
var<workgroup> nxt: array<f32, 1024>;

fn activate(v: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(v, 0.0); }
        case 2u: { return tanh(v); }
        case 3u: { return 1.0 / (1.0 + exp(-v)); }
        default: { return v; }
    }
}

#include "common/mlp_layer.wgsl" L=0 B0=2 B1=3 B2=4
#include "common/mlp_layer.wgsl" L=1 B0=5 B1=6 B2=7
#include "common/mlp_layer.wgsl" L=2 B0=8 B1=9 B2=10
#include "common/mlp_layer.wgsl" L=3 B0=11 B1=12 B2=13

@compute @workgroup_size({{WG}})
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.x;
    let k0 = params.layer[0].k;
    for (var j = lid.x; j < k0; j += WG) {
        cur[j] = x[row * k0 + j];
    }
    workgroupBarrier();
    for (var l = 0u; l < params.layers; l++) {
        let layer = params.layer[l];
        switch l {
            case 0u: { mlp_layer_0(layer, row, lid.x); }
            case 1u: { mlp_layer_1(layer, row, lid.x); }
            case 2u: { mlp_layer_2(layer, row, lid.x); }
            default: { mlp_layer_3(layer, row, lid.x); }
        }
        workgroupBarrier();
        // A sibling next reads this layer's input, which `cur` still holds.
        let sibling_next = l + 1u < params.layers && (params.layer[l + 1u].flags & 2u) != 0u;
        if (!sibling_next) {
            for (var j = lid.x; j < layer.n; j += WG) {
                cur[j] = nxt[j];
            }
        }
        workgroupBarrier();
    }
    for (var j = lid.x; j < params.copy_cols; j += WG) {
        let idx = row * params.copy_dst_stride + params.copy_dst_col + j;
        var value = cur[params.copy_src_col + j];
        if (params.copy_accumulate != 0u) { value += copy_dst[idx]; }
        copy_dst[idx] = value;
    }
}
