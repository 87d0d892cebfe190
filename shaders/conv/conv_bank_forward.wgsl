// Multi-width 1-D convolution bank over a trajectory window, ReLU, and a
// global max-pool over time, in one pass.
//   x      [B, T, F]   window (T time steps of F features)
//   filter f has height h_f and spans the whole feature width, so its weights
//          are one contiguous block of h_f * F values at table[f].y, and the
//          window slice it sees at time t is the contiguous x[b, t..t+h_f, :].
//   y[b, f] = max_t relu(bias[f] + <w_f, x[b, t..t+h_f, :]>),  t in [0, T - h_f]
//   argmax[b, f] = the first t attaining the maximum (kept for the backward pass).
// Since relu is monotone, max_t relu(z_t) = relu(max_t z_t): we pool z, then clamp.
// Each invocation owns one (b, f) and computes four time steps at once, so each
// weight load is reused four times.
#include "common/index.wgsl"

struct Params { batch: u32, time: u32, features: u32, filters: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> bias: array<f32>;
@group(0) @binding(4) var<storage, read> table: array<vec2<u32>>;   // (height, weight offset)
@group(0) @binding(5) var<storage, read_write> y: array<f32>;
@group(0) @binding(6) var<storage, read_write> argmax: array<u32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let idx = linear_index(gid, groups);
    if (idx >= params.batch * params.filters) { return; }
    let b = idx / params.filters;
    let f = idx % params.filters;
    let height = table[f].x;
    let w_off = table[f].y;
    let span = height * params.features;
    let positions = params.time - height + 1u;
    let x_base = b * params.time * params.features;
    let fs = params.features;

    var best = -3.4028235e38;
    var best_t = 0u;
    var t = 0u;
    // Four positions per pass: x slices for t..t+3 are offset by F from each other.
    for (; t + 4u <= positions; t += 4u) {
        var z = vec4<f32>(0.0);
        let base = x_base + t * fs;
        for (var j = 0u; j < span; j++) {
            let wj = w[w_off + j];
            z += wj * vec4<f32>(x[base + j], x[base + fs + j], x[base + 2u * fs + j], x[base + 3u * fs + j]);
        }
        for (var q = 0u; q < 4u; q++) {
            if (z[q] > best) { best = z[q]; best_t = t + q; }
        }
    }
    for (; t < positions; t++) {
        var z = 0.0;
        let base = x_base + t * fs;
        for (var j = 0u; j < span; j++) {
            z += w[w_off + j] * x[base + j];
        }
        if (z > best) { best = z; best_t = t; }
    }
    y[idx] = max(best + bias[f], 0.0);
    argmax[idx] = best_t;
}
