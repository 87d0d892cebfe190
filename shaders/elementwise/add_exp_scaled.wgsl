// out = a + k * exp(log_s[0]) * b, with log_s a one-value tensor on the
// device: SAC's temperature enters as log alpha (the parameter the entropy
// tuning trains), so every use sees the current alpha without a copy (the
// soft value min Q - alpha logp, the actor's loss and its log-prob gradient).
#include "common/index.wgsl"

struct Params { len: u32, k: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> a: array<f32>;
@group(0) @binding(2) var<storage, read> b: array<f32>;
@group(0) @binding(3) var<storage, read> log_s: array<f32>;
@group(0) @binding(4) var<storage, read_write> out: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i < params.len) { out[i] = a[i] + params.k * exp(log_s[0]) * b[i]; }
}
