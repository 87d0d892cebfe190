// Highway gate: y = s * relu(h) + (1 - s) * x, s = sigmoid(h), where h = W x + b
// comes from a dense layer with identity activation.
#include "common/index.wgsl"

struct Params { len: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> h: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read_write> y: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let s = 1.0 / (1.0 + exp(-h[i]));
    y[i] = s * max(h[i], 0.0) + (1.0 - s) * x[i];
}
