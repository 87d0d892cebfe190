// Two dense layers and their pairwise product in one dispatch, replacing
// two linear/matmul (identity activation) and elementwise/pairwise_forward
// (see `nn::fusion`):
//   ca = xa wa + bias_a,  cb = xb wb + bias_b   (both [rows, n], both written)
//   out = sigmoid(ca) * relu(cb)
// Each invocation holds a 4 x 4 tile of both products, as linear/matmul
// does. Every tensor has its own binding (a missing bias binds its layer's
// weights, unread).
struct Params {
    rows: u32, n: u32, ka: u32, kb: u32,
    has_bias: u32,   // bit 0: bias_a, bit 1: bias_b
    _p0: u32, _p1: u32, _p2: u32,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> xa: array<f32>;
@group(0) @binding(2) var<storage, read> wa: array<f32>;
@group(0) @binding(3) var<storage, read> bias_a: array<f32>;
@group(0) @binding(4) var<storage, read> xb: array<f32>;
@group(0) @binding(5) var<storage, read> wb: array<f32>;
@group(0) @binding(6) var<storage, read> bias_b: array<f32>;
@group(0) @binding(7) var<storage, read_write> ca: array<f32>;
@group(0) @binding(8) var<storage, read_write> cb: array<f32>;
@group(0) @binding(9) var<storage, read_write> out: array<f32>;

#include "common/pairwise_product.wgsl" L=a
#include "common/pairwise_product.wgsl" L=b

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if (row0 >= params.rows || col0 >= params.n) { return; }
    let last_row = params.rows - 1u;
    let last_col = params.n - 1u;
    let r = vec4<u32>(min(row0, last_row), min(row0 + 1u, last_row), min(row0 + 2u, last_row), min(row0 + 3u, last_row));
    let c = vec4<u32>(min(col0, last_col), min(col0 + 1u, last_col), min(col0 + 2u, last_col), min(col0 + 3u, last_col));
    let a = product_a(params.ka, r, c);
    let b = product_b(params.kb, r, c);
    var bias_av = vec4<f32>(0.0);
    var bias_bv = vec4<f32>(0.0);
    if ((params.has_bias & 1u) != 0u) {
        bias_av = vec4<f32>(bias_a[c.x], bias_a[c.y], bias_a[c.z], bias_a[c.w]);
    }
    if ((params.has_bias & 2u) != 0u) {
        bias_bv = vec4<f32>(bias_b[c.x], bias_b[c.y], bias_b[c.z], bias_b[c.w]);
    }
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + i;
        if (row >= params.rows) { break; }
        let va = a[i] + bias_av;
        let vb = b[i] + bias_bv;
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + j;
            if (col >= params.n) { break; }
            let idx = row * params.n + col;
            ca[idx] = va[j];
            cb[idx] = vb[j];
            out[idx] = max(vb[j], 0.0) / (1.0 + exp(-va[j]));
        }
    }
}
