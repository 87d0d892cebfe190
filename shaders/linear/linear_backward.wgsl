// One dense layer's backward pass in one dispatch, replacing the sequence
// activation_backward, weight-gradient matmul, sum_rows, input-gradient
// matmul (any of them may be absent, see `nn::fusion`):
//   dz = dy * act'(y)            [rows, outputs]  (act identity: dz = dy)
//   dw (+)= x^T dz               [inputs, outputs]
//   db (+)= scale * sum_r dz     [outputs]
//   dx (+)= dz w^T               [rows, inputs]
// Workgroups are split by role along x: the first `dw_groups` compute 32 x 32
// tiles of dw, the next `dx_groups` tiles of dx, the rest 64 columns each of
// db and dz (each column's rows summed in order, as sum_rows does). Tiles
// recompute dz from dy and y where they load it, so no workgroup waits for
// another. Each invocation holds a 4 x 4 register tile, as linear/matmul does.
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read> w: array<f32>;
@group(0) @binding(3) var<storage, read> y: array<f32>;
@group(0) @binding(4) var<storage, read> dy: array<f32>;
@group(0) @binding(5) var<storage, read_write> dw: array<f32>;
@group(0) @binding(6) var<storage, read_write> db: array<f32>;
@group(0) @binding(7) var<storage, read_write> dx: array<f32>;
@group(0) @binding(8) var<storage, read_write> dz: array<f32>;

#include "common/linear_backward_params.wgsl"


// dz at (row, column), from the incoming gradient and the activation's output.
fn dz_at(r: u32, o: u32) -> f32 {
    let i = r * params.outputs + o;
    let g = dy[i];
    switch params.act {
        case 1u: { return select(0.0, g, y[i] > 0.0); }
        case 2u: { let v = y[i]; return g * (1.0 - v * v); }
        case 3u: { let v = y[i]; return g * (v * (1.0 - v)); }
        default: { return g; }
    }
}

fn store(out_is_dw: bool, row: u32, col: u32, value: f32, accumulate: bool) {
    if (out_is_dw) {
        let idx = row * params.outputs + col;
        var v = value;
        if (accumulate) { v += dw[idx]; }
        dw[idx] = v;
    } else {
        let idx = row * params.inputs + col;
        var v = value;
        if (accumulate) { v += dx[idx]; }
        dx[idx] = v;
    }
}

@compute @workgroup_size(8, 8)
fn main(@builtin(workgroup_id) wg: vec3<u32>, @builtin(local_invocation_id) lid: vec3<u32>) {
    let group = wg.x;
    if (group < params.dw_groups + params.dx_groups) {
        let is_dw = group < params.dw_groups;
        var tile = group;
        var tiles_x = params.dw_tiles_x;
        var m = params.inputs;
        var n = params.outputs;
        if (!is_dw) {
            tile = group - params.dw_groups;
            tiles_x = params.dx_tiles_x;
            m = params.rows;
            n = params.inputs;
        }
        let row0 = (tile / tiles_x) * 32u + lid.y * 4u;
        let col0 = (tile % tiles_x) * 32u + lid.x * 4u;
        if (row0 >= m || col0 >= n) { return; }
        let r = vec4<u32>(min(row0, m - 1u), min(row0 + 1u, m - 1u), min(row0 + 2u, m - 1u), min(row0 + 3u, m - 1u));
        let c = vec4<u32>(min(col0, n - 1u), min(col0 + 1u, n - 1u), min(col0 + 2u, n - 1u), min(col0 + 3u, n - 1u));
        var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
        if (is_dw) {
            // dw[i, o] = sum over batch rows b of x[b, i] dz[b, o]
            for (var b = 0u; b < params.rows; b++) {
                let g = vec4<f32>(dz_at(b, c.x), dz_at(b, c.y), dz_at(b, c.z), dz_at(b, c.w));
                for (var i = 0u; i < 4u; i++) {
                    acc[i] += x[b * params.inputs + r[i]] * g;
                }
            }
        } else {
            // dx[b, i] = sum over outputs o of dz[b, o] w[i, o]
            for (var o = 0u; o < params.outputs; o++) {
                let wv = vec4<f32>(w[c.x * params.outputs + o], w[c.y * params.outputs + o], w[c.z * params.outputs + o], w[c.w * params.outputs + o]);
                for (var i = 0u; i < 4u; i++) {
                    acc[i] += dz_at(r[i], o) * wv;
                }
            }
        }
        let accumulate = select(has(5u), has(1u), is_dw);
        for (var i = 0u; i < 4u; i++) {
            let row = row0 + i;
            if (row >= m) { break; }
            for (var j = 0u; j < 4u; j++) {
                let col = col0 + j;
                if (col >= n) { break; }
                store(is_dw, row, col, acc[i][j], accumulate);
            }
        }
        return;
    }
    // Columns: dz written, db summed over the rows in order.
    let o = (group - params.dw_groups - params.dx_groups) * 64u + lid.y * 8u + lid.x;
    if (o >= params.outputs) { return; }
    var sum = 0.0;
    for (var b = 0u; b < params.rows; b++) {
        let g = dz_at(b, o);
        if (has(6u)) { dz[b * params.outputs + o] = g; }
        sum += g;
    }
    if (has(2u)) {
        var v = params.db_scale * sum;
        if (has(3u)) { v += db[o]; }
        db[o] = v;
    }
}
