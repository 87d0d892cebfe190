// linear/pairwise_layers (see pairwise_layers.wgsl for the contract) where
// both layers' inputs and the common output width are multiples of 4: every
// operand is read and every result written as vec4s, as linear/matmul_vec4
// does.
struct Params {
    rows: u32, n: u32, ka: u32, kb: u32,
    has_bias: u32,
    _p0: u32, _p1: u32, _p2: u32,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> xa: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> wa: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> bias_a: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> xb: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read> wb: array<vec4<f32>>;
@group(0) @binding(6) var<storage, read> bias_b: array<vec4<f32>>;
@group(0) @binding(7) var<storage, read_write> ca: array<vec4<f32>>;
@group(0) @binding(8) var<storage, read_write> cb: array<vec4<f32>>;
@group(0) @binding(9) var<storage, read_write> out: array<vec4<f32>>;

#include "common/pairwise_product_vec4.wgsl" L=a
#include "common/pairwise_product_vec4.wgsl" L=b

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col4 = gid.x;
    if (row0 >= params.rows || col4 * 4u >= params.n) { return; }
    let last = params.rows - 1u;
    let r = vec4<u32>(min(row0, last), min(row0 + 1u, last), min(row0 + 2u, last), min(row0 + 3u, last));
    let a = product_a(params.ka, r, col4);
    let b = product_b(params.kb, r, col4);
    var bias_av = vec4<f32>(0.0);
    var bias_bv = vec4<f32>(0.0);
    if ((params.has_bias & 1u) != 0u) { bias_av = bias_a[col4]; }
    if ((params.has_bias & 2u) != 0u) { bias_bv = bias_b[col4]; }
    let n4 = params.n / 4u;
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + i;
        if (row >= params.rows) { break; }
        let va = a[i] + bias_av;
        let vb = b[i] + bias_bv;
        let idx = row * n4 + col4;
        ca[idx] = va;
        cb[idx] = vb;
        out[idx] = max(vb, vec4<f32>(0.0)) / (1.0 + exp(-va));
    }
}
