// Gradients of highway_forward:
//   dh = dy * (s (1 - s) (relu(h) - x) + s [h > 0])
//   dx = dy * (1 - s)        (the direct path; the path through W is added by
//                             the dense layer's input gradient, accumulating)
#include "common/index.wgsl"

struct Params { len: u32, _p0: u32, _p1: u32, _p2: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> h: array<f32>;
@group(0) @binding(2) var<storage, read> x: array<f32>;
@group(0) @binding(3) var<storage, read> dy: array<f32>;
@group(0) @binding(4) var<storage, read_write> dh: array<f32>;
@group(0) @binding(5) var<storage, read_write> dx: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let hv = h[i];
    let s = 1.0 / (1.0 + exp(-hv));
    let g = dy[i];
    dh[i] = g * (s * (1.0 - s) * (max(hv, 0.0) - x[i]) + select(0.0, s, hv > 0.0));
    dx[i] = g * (1.0 - s);
}
