// Reparameterised sample with clipped noise:
//   eps = clamp(normal(seed, stream, counters[slot], i), -clip, clip)
//   z   = mu + exp(clamp(log_sigma, lo, hi)) * eps
// eps is stored for the backward pass. clip = 0 gives the mean; a huge clip
// (f32::MAX) gives unclipped noise.
#include "common/rng.wgsl"
#include "common/index.wgsl"

struct Params { len: u32, clip: f32, lo: f32, hi: f32, seed: u32, stream: u32, counter_slot: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read> mu: array<f32>;
@group(0) @binding(3) var<storage, read> log_sigma: array<f32>;
@group(0) @binding(4) var<storage, read_write> z: array<f32>;
@group(0) @binding(5) var<storage, read_write> eps: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let e = clamp(rng_normal(params.seed, params.stream, counters[params.counter_slot], i), -params.clip, params.clip);
    eps[i] = e;
    z[i] = mu[i] + exp(clamp(log_sigma[i], params.lo, params.hi)) * e;
}
