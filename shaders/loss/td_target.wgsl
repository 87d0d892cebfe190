// One-step TD target: y = r + gamma (1 - done) q_next, per batch row.
#include "common/index.wgsl"

struct Params { len: u32, gamma: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> reward: array<f32>;
@group(0) @binding(2) var<storage, read> done: array<f32>;
@group(0) @binding(3) var<storage, read> q_next: array<f32>;
@group(0) @binding(4) var<storage, read_write> y: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i < params.len) { y[i] = reward[i] + params.gamma * (1.0 - done[i]) * q_next[i]; }
}
