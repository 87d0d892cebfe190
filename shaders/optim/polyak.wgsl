// Soft target update: target = (1 - tau) target + tau source (DDPG's target networks).
#include "common/index.wgsl"

struct Params { len: u32, tau: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> source: array<f32>;
@group(0) @binding(2) var<storage, read_write> target_params: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i < params.len) { target_params[i] = (1.0 - params.tau) * target_params[i] + params.tau * source[i]; }
}
