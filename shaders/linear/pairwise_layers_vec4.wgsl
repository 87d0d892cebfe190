// linear/pairwise_layers (see pairwise_layers.wgsl for the contract) where
// both layers' inputs and the common output width are multiples of 4: every
// operand is read and every result written as vec4s, as linear/matmul_vec4
// does. Offsets are in vec4s (every tensor starts on a 256-byte boundary).
struct Params {
    rows: u32, n: u32, ka: u32, kb: u32,
    xa: u32, wa: u32, bias_a: u32, ca: u32,
    xb: u32, wb: u32, bias_b: u32, cb: u32,
    out: u32,
    has_bias: u32,
    _p0: u32, _p1: u32,
}
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read_write> data: array<vec4<f32>>;

fn product(x: u32, w: u32, k: u32, r: vec4<u32>, col4: u32) -> array<vec4<f32>, 4> {
    let n4 = params.n / 4u;
    let k4 = k / 4u;
    var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var q = 0u; q < k4; q++) {
        let b0 = data[w + (4u * q) * n4 + col4];
        let b1 = data[w + (4u * q + 1u) * n4 + col4];
        let b2 = data[w + (4u * q + 2u) * n4 + col4];
        let b3 = data[w + (4u * q + 3u) * n4 + col4];
        for (var i = 0u; i < 4u; i++) {
            let av = data[x + r[i] * k4 + q];
            acc[i] += av.x * b0 + av.y * b1 + av.z * b2 + av.w * b3;
        }
    }
    return acc;
}

@compute @workgroup_size(8, 8)
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let row0 = gid.y * 4u;
    let col4 = gid.x;
    if (row0 >= params.rows || col4 * 4u >= params.n) { return; }
    let last = params.rows - 1u;
    let r = vec4<u32>(min(row0, last), min(row0 + 1u, last), min(row0 + 2u, last), min(row0 + 3u, last));
    let a = product(params.xa, params.wa, params.ka, r, col4);
    let b = product(params.xb, params.wb, params.kb, r, col4);
    var bias_a = vec4<f32>(0.0);
    var bias_b = vec4<f32>(0.0);
    if ((params.has_bias & 1u) != 0u) { bias_a = data[params.bias_a + col4]; }
    if ((params.has_bias & 2u) != 0u) { bias_b = data[params.bias_b + col4]; }
    let n4 = params.n / 4u;
    for (var i = 0u; i < 4u; i++) {
        let row = row0 + i;
        if (row >= params.rows) { break; }
        let va = a[i] + bias_a;
        let vb = b[i] + bias_b;
        let idx = row * n4 + col4;
        data[params.ca + idx] = va;
        data[params.cb + idx] = vb;
        data[params.out + idx] = max(vb, vec4<f32>(0.0)) / (1.0 + exp(-va));
    }
}
