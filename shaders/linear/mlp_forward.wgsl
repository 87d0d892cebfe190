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
// dispatch and a barrier per layer. All tensors are offsets into one bound
// range of the arena.
struct Layer {
    w: u32, bias: u32, c: u32,
    k: u32, n: u32,
    act: u32,        // 0 identity, 1 ReLU, 2 tanh, 3 sigmoid
    has_bias: u32,
    flags: u32,      // bit 0: W transposed, bit 1: sibling (reads the previous layer's input)
}
struct Params {
    rows: u32, layers: u32, x: u32,
    copy_cols: u32,          // 0: no copy
    copy_src_col: u32, copy_dst: u32, copy_dst_stride: u32, copy_accumulate: u32,
    layer: array<Layer, 4>,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<f32>;

const WG: u32 = 64u;
var<workgroup> cur: array<f32, 1024>;
var<workgroup> nxt: array<f32, 1024>;

fn activate(x: f32, act: u32) -> f32 {
    switch act {
        case 1u: { return max(x, 0.0); }
        case 2u: { return tanh(x); }
        case 3u: { return 1.0 / (1.0 + exp(-x)); }
        default: { return x; }
    }
}

@compute @workgroup_size(64)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let row = wg.x;
    let k0 = params.layer[0].k;
    for (var j = lid.x; j < k0; j += WG) {
        cur[j] = data[params.x + row * k0 + j];
    }
    workgroupBarrier();
    for (var l = 0u; l < params.layers; l++) {
        let layer = params.layer[l];
        let transposed = (layer.flags & 1u) != 0u;
        for (var j = lid.x; j < layer.n; j += WG) {
            var acc = 0.0;
            if (transposed) {
                for (var q = 0u; q < layer.k; q++) {
                    acc += cur[q] * data[layer.w + j * layer.k + q];
                }
            } else {
                for (var q = 0u; q < layer.k; q++) {
                    acc += cur[q] * data[layer.w + q * layer.n + j];
                }
            }
            if (layer.has_bias != 0u) { acc += data[layer.bias + j]; }
            let value = activate(acc, layer.act);
            nxt[j] = value;
            data[layer.c + row * layer.n + j] = value;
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
        let idx = params.copy_dst + row * params.copy_dst_stride + j;
        var value = cur[params.copy_src_col + j];
        if (params.copy_accumulate != 0u) { value += data[idx]; }
        data[idx] = value;
    }
}
