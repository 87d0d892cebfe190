// Gradients of pairwise_forward: with s = sigmoid(a),
//   da = dout * relu(b) * s (1 - s),   db = dout * s * [b > 0]
#include "common/index.wgsl"

struct Params { len: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> dout: array<f32>;
@group(0) @binding(4) var<storage, read_write> da: array<f32>;
@group(0) @binding(5) var<storage, read_write> db: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let s = 1.0 / (1.0 + exp(-a[i]));
    let g = dout[i];
    da[i] = g * max(b[i], 0.0) * s * (1.0 - s);
    db[i] = select(0.0, g * s, b[i] > 0.0);
}
