// Input gradient of conv_bank_forward (needed when an aggregation layer sits
// below the convolutions):
//   dx[b, t, c] = sum_f g[b, f] * w_f[(t - s) * F + c]   where s = argmax[b, f], s <= t < s + h_f
// with g the ReLU-gated output gradient. One invocation per element of dx,
// looping over the filters in order (deterministic).
#include "common/index.wgsl"

struct Params { batch: u32, time: u32, features: u32, filters: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> w: array<f32>;
@group(0) @binding(2) var<storage, read> y: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read> argmax: array<u32>;
@group(0) @binding(5) var<storage, read> table: array<vec2<u32>>;
@group(0) @binding(6) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    let row = params.time * params.features;
    if (idx >= params.batch * row) { return; }
    let b = idx / row;
    let t = (idx % row) / params.features;
    let c = idx % params.features;
    var acc = 0.0;
    for (var f = 0u; f < params.filters; f++) {
        let o = b * params.filters + f;
        let s = argmax[o];
        let height = table[f].x;
        if (t >= s && t < s + height && y[o] > 0.0) {
            acc += dy[o] * w[table[f].y + (t - s) * params.features + c];
        }
    }
    dx[idx] = acc;
}
