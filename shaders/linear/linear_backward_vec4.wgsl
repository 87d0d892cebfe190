// linear/linear_backward (see linear_backward.wgsl for the contract) for
// layers whose inputs and outputs are multiples of 4: x, w, y and dy are read
// as vec4s, as linear/matmul_vec4 reads its operands (on lavapipe each load
// costs about as much as the arithmetic it feeds).
//   dw tile (4 inputs x 4 outputs): per batch row, x's 4 inputs and dz's 4
//       outputs (from dy and y) as vec4s, 16 FMAs for 3 loads;
//   dx tile (4 rows x 4 inputs): per 4 outputs, 4 rows of w and 4 rows of dz
//       as vec4s, 64 FMAs for 12 loads.
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<vec4<f32>>;
@group(0) @binding(2) var<storage, read> w: array<vec4<f32>>;
@group(0) @binding(3) var<storage, read> y: array<vec4<f32>>;
@group(0) @binding(4) var<storage, read> dy: array<vec4<f32>>;
@group(0) @binding(5) var<storage, read_write> dw: array<f32>;
@group(0) @binding(6) var<storage, read_write> db: array<f32>;
@group(0) @binding(7) var<storage, read_write> dx: array<f32>;
@group(0) @binding(8) var<storage, read_write> dz: array<f32>;

#include "common/linear_backward_params.wgsl"


// dz at row r, outputs 4q .. 4q + 3.
fn dz4(r: u32, q: u32) -> vec4<f32> {
    let i = r * (params.outputs / 4u) + q;
    let g = dy[i];
    switch params.act {
        case 1u: { return select(vec4<f32>(0.0), g, y[i] > vec4<f32>(0.0)); }
        case 2u: { let v = y[i]; return g * (1.0 - v * v); }
        case 3u: { let v = y[i]; return g * (v * (1.0 - v)); }
        default: { return g; }
    }
}

@compute @workgroup_size(8, 8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let group = wg.x;
    let in4 = params.inputs / 4u;
    let out4 = params.outputs / 4u;
    if (group < params.dw_groups) {
        let row0 = (group / params.dw_tiles_x) * 32u + lid.y * 4u;   // inputs
        let col0 = (group % params.dw_tiles_x) * 32u + lid.x * 4u;   // outputs
        if (row0 >= params.inputs || col0 >= params.outputs) { return; }
        var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
        for (var b = 0u; b < params.rows; b++) {
            let g = dz4(b, col0 / 4u);
            let xv = x[b * in4 + row0 / 4u];
            acc[0] += xv.x * g;
            acc[1] += xv.y * g;
            acc[2] += xv.z * g;
            acc[3] += xv.w * g;
        }
        for (var i = 0u; i < 4u; i++) {
            for (var j = 0u; j < 4u; j++) {
                let idx = (row0 + i) * params.outputs + col0 + j;
                var v = acc[i][j];
                if (has(1u)) { v += dw[idx]; }
                dw[idx] = v;
            }
        }
        return;
    }
    if (group < params.dw_groups + params.dx_groups) {
        let tile = group - params.dw_groups;
        let row0 = (tile / params.dx_tiles_x) * 32u + lid.y * 4u;   // batch rows
        let col0 = (tile % params.dx_tiles_x) * 32u + lid.x * 4u;   // inputs
        if (row0 >= params.rows || col0 >= params.inputs) { return; }
        let last = params.rows - 1u;
        let r = vec4<u32>(min(row0, last), min(row0 + 1u, last), min(row0 + 2u, last), min(row0 + 3u, last));
        var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
        for (var q = 0u; q < out4; q++) {
            let wc = array<vec4<f32>, 4>(w[col0 * out4 + q], w[(col0 + 1u) * out4 + q], w[(col0 + 2u) * out4 + q], w[(col0 + 3u) * out4 + q]);
            for (var i = 0u; i < 4u; i++) {
                let d = dz4(r[i], q);
                acc[i] += vec4<f32>(dot(d, wc[0]), dot(d, wc[1]), dot(d, wc[2]), dot(d, wc[3]));
            }
        }
        for (var i = 0u; i < 4u; i++) {
            let row = row0 + i;
            if (row >= params.rows) { break; }
            for (var j = 0u; j < 4u; j++) {
                let idx = row * params.inputs + col0 + j;
                var v = acc[i][j];
                if (has(5u)) { v += dx[idx]; }
                dx[idx] = v;
            }
        }
        return;
    }
    // Columns: dz written, db summed over the rows in order.
    let o = (group - params.dw_groups - params.dx_groups) * 64u + lid.y * 8u + lid.x;
    if (o >= params.outputs) { return; }
    var sum = 0.0;
    for (var b = 0u; b < params.rows; b++) {
        let g = dz4(b, o / 4u)[o % 4u];
        if (has(6u)) { dz[b * params.outputs + o] = g; }
        sum += g;
    }
    if (has(2u)) {
        var v = params.db_scale * sum;
        if (has(3u)) { v += db[o]; }
        db[o] = v;
    }
}
