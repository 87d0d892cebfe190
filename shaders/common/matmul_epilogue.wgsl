// What the matmul kernels share: their parameters, and the epilogue (bias,
// activation, optional accumulation into C, stores skipped past the
// matrix's edges). Uses the including kernel's `params`, `bias` and `c`.

struct Params {
    m: u32, n: u32, k: u32,
    act: u32,         // 0 identity, 1 ReLU, 2 tanh, 3 sigmoid
    has_bias: u32,
    accumulate: u32,  // 1: C += result (gradient accumulation)
    _p0: u32, _p1: u32,
}

fn activate(x: f32) -> f32 {
    switch params.act {
        case 1u: { return max(x, 0.0); }
        case 2u: { return tanh(x); }
        case 3u: { return 1.0 / (1.0 + exp(-x)); }
        default: { return x; }
    }
}

// Writes the 4 x 4 tile at (row0, col0); cc are its (clamped) columns.
fn store_tile(row0: u32, col0: u32, cc: vec4<u32>, acc: array<vec4<f32>, 4>) {
    var bias_v = vec4<f32>(0.0);
    if (params.has_bias != 0u) {
        bias_v = vec4<f32>(bias[cc.x], bias[cc.y], bias[cc.z], bias[cc.w]);
    }
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + i;
        if (row >= params.m) { break; }
        let tile = acc[i] + bias_v;
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + j;
            if (col >= params.n) { break; }
            let idx = row * params.n + col;
            var value = activate(tile[j]);
            if (params.accumulate != 0u) { value += c[idx]; }
            c[idx] = value;
        }
    }
}
