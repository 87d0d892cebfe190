// Multi-width 1-D convolution bank over a trajectory window, ReLU, and a
// global max-pool over time, in one pass.
//   x      [B, T, F]   window (T time steps of F features)
//   filter f has height h_f and spans the whole feature width, so its weights
//          are one contiguous block of h_f * F values, and the window slice
//          it sees at time t is the contiguous x[b, t..t+h_f, :].
//   y[b, f] = max_t relu(bias[f] + <w_f, x[b, t..t+h_f, :]>),  t in [0, T - h_f]
//   argmax[b, f] = the first t attaining the maximum (kept for the backward pass).
// Since relu is monotone, max_t relu(z_t) = relu(max_t z_t): we pool z, then clamp.
//
// Each invocation owns one window b and a group of up to 5 filters of the
// same height (`groups`, built by the host; the paper's counts are all
// multiples of 5), and computes 4 time steps of all 5 at once: per weight
// index, 5 weight loads and 4 window loads feed 20 FMAs, the loads a CPU
// adapter (lavapipe) pays per SIMD lane. Neighbouring invocations are
// neighbouring windows of the same group, so they run the same loop bounds.
// Past the group's count the last filter is computed again and not stored;
// past the last time step the last one is (an equal value never replaces the
// first maximum, so argmax is unchanged).
#include "common/index.wgsl"
#include "common/conv_forward_groups.wgsl"

// Keeps the first maximum over the 4 time steps from t0 of one filter.
fn pool(z: vec4<f32>, t0: u32, last: u32, best: ptr<function, f32>, best_t: ptr<function, u32>) {
    for (var q = 0u; q < 4u; q++) {
        if (z[q] > *best) { *best = z[q]; *best_t = min(t0 + q, last); }
    }
}

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) num_groups: vec3<u32>) {
    let idx = linear_index(gid, num_groups);
    if (idx >= params.batch * params.groups) { return; }
    let it = group_item(idx);
    let b = it.b; let f0 = it.f0; let count = it.count; let span = it.span; let positions = it.positions;
    let fs = params.features;
    let last = positions - 1u;
    let x_base = it.x_base;
    let w0 = it.w[0]; let w1 = it.w[1]; let w2 = it.w[2]; let w3 = it.w[3]; let w4 = it.w[4];

    // The running maximum of each filter and its first time step.
    var best0 = -3.4028235e38; var best1 = best0; var best2 = best0; var best3 = best0; var best4 = best0;
    var at0 = 0u; var at1 = 0u; var at2 = 0u; var at3 = 0u; var at4 = 0u;
    for (var t = 0u; t < positions; t += 4u) {
        // Window slices of time steps t .. t + 3 (clamped to the last).
        let x0 = x_base + t * fs;
        let x1 = x_base + min(t + 1u, last) * fs;
        let x2 = x_base + min(t + 2u, last) * fs;
        let x3 = x_base + min(t + 3u, last) * fs;
        var z0 = vec4<f32>(0.0);
        var z1 = vec4<f32>(0.0);
        var z2 = vec4<f32>(0.0);
        var z3 = vec4<f32>(0.0);
        var z4 = vec4<f32>(0.0);
        for (var j = 0u; j < span; j++) {
            let xv = vec4<f32>(x[x0 + j], x[x1 + j], x[x2 + j], x[x3 + j]);
            z0 += w[w0 + j] * xv;
            z1 += w[w1 + j] * xv;
            z2 += w[w2 + j] * xv;
            z3 += w[w3 + j] * xv;
            z4 += w[w4 + j] * xv;
        }
        pool(z0, t, last, &best0, &at0);
        pool(z1, t, last, &best1, &at1);
        pool(z2, t, last, &best2, &at2);
        pool(z3, t, last, &best3, &at3);
        pool(z4, t, last, &best4, &at4);
    }
    store(b, f0, best0, at0);
    if (count > 1u) { store(b, f0 + 1u, best1, at1); }
    if (count > 2u) { store(b, f0 + 2u, best2, at2); }
    if (count > 3u) { store(b, f0 + 3u, best3, at3); }
    if (count > 4u) { store(b, f0 + 4u, best4, at4); }
}
