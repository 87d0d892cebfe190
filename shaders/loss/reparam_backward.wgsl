// Gradients of reparam_forward, added to what is there if accumulate = 1
// (the KL term writes its gradients first):
//   dmu (+)= dz,   dlog_sigma (+)= dz * exp(l) * eps * [lo <= log_sigma <= hi]
#include "common/index.wgsl"

struct Params { len: u32, lo: f32, hi: f32, accumulate: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> log_sigma: array<f32>;
@group(0) @binding(2) var<storage, read> eps: array<f32>;
@group(0) @binding(3) var<storage, read> dz: array<f32>;
@group(0) @binding(4) var<storage, read_write> dmu: array<f32>;
@group(0) @binding(5) var<storage, read_write> dlog_sigma: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let raw = log_sigma[i];
    let inside = raw >= params.lo && raw <= params.hi;
    let g = dz[i];
    var gm = g;
    var gl = select(0.0, g * exp(clamp(raw, params.lo, params.hi)) * eps[i], inside);
    if (params.accumulate != 0u) {
        gm += dmu[i];
        gl += dlog_sigma[i];
    }
    dmu[i] = gm;
    dlog_sigma[i] = gl;
}
