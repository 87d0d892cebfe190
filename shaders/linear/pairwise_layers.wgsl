// Two dense layers and their pairwise product in one dispatch, replacing
// two linear/matmul (identity activation) and elementwise/pairwise_forward
// (see `nn::fusion`):
//   ca = xa wa + bias_a,  cb = xb wb + bias_b   (both [rows, n], both written)
//   out = sigmoid(ca) * relu(cb)
// Each invocation holds a 4 x 4 tile of both products, as linear/matmul
// does. All tensors are offsets into one bound range of the arena.
struct Params {
    rows: u32, n: u32, ka: u32, kb: u32,
    xa: u32, wa: u32, bias_a: u32, ca: u32,
    xb: u32, wb: u32, bias_b: u32, cb: u32,
    out: u32,
    has_bias: u32,   // bit 0: bias_a, bit 1: bias_b
    _p0: u32, _p1: u32,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<f32>;

fn product(x: u32, w: u32, k: u32, r: vec4<u32>, c: vec4<u32>) -> array<vec4<f32>, 4> {
    var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var q = 0u; q < k; q++) {
        let row = w + q * params.n;
        let wv = vec4<f32>(data[row + c.x], data[row + c.y], data[row + c.z], data[row + c.w]);
        for (var i = 0u; i < 4u; i++) {
            acc[i] += data[x + r[i] * k + q] * wv;
        }
    }
    return acc;
}

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col0 = gid.x * 4u;
    if (row0 >= params.rows || col0 >= params.n) { return; }
    let last_row = params.rows - 1u;
    let last_col = params.n - 1u;
    let r = vec4<u32>(min(row0, last_row), min(row0 + 1u, last_row), min(row0 + 2u, last_row), min(row0 + 3u, last_row));
    let c = vec4<u32>(min(col0, last_col), min(col0 + 1u, last_col), min(col0 + 2u, last_col), min(col0 + 3u, last_col));
    let a = product(params.xa, params.wa, params.ka, r, c);
    let b = product(params.xb, params.wb, params.kb, r, c);
    var bias_a = vec4<f32>(0.0);
    var bias_b = vec4<f32>(0.0);
    if ((params.has_bias & 1u) != 0u) {
        bias_a = vec4<f32>(data[params.bias_a + c.x], data[params.bias_a + c.y], data[params.bias_a + c.z], data[params.bias_a + c.w]);
    }
    if ((params.has_bias & 2u) != 0u) {
        bias_b = vec4<f32>(data[params.bias_b + c.x], data[params.bias_b + c.y], data[params.bias_b + c.z], data[params.bias_b + c.w]);
    }
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + i;
        if (row >= params.rows) { break; }
        let va = a[i] + bias_a;
        let vb = b[i] + bias_b;
        for (var j = 0u; j < 4u; j++) {
            let col = col0 + j;
            if (col >= params.n) { break; }
            let idx = row * params.n + col;
            data[params.ca + idx] = va[j];
            data[params.cb + idx] = vb[j];
            data[params.out + idx] = max(vb[j], 0.0) / (1.0 + exp(-va[j]));
        }
    }
}
