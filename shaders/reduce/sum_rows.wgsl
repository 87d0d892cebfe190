// Column sums over the batch: out[n] (+)= scale * sum_r x[r * cols + n].
// One invocation per column walks the rows in order: deterministic, no atomics.
struct Params { rows: u32, cols: u32, scale: f32, accumulate: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>) {
    let n = gid.x;
    if (n >= params.cols) { return; }
    var acc = 0.0;
    for (var r = 0u; r < params.rows; r++) {
        acc += x[r * params.cols + n];
    }
    var result = params.scale * acc;
    if (params.accumulate != 0u) { result += out[n]; }
    out[n] = result;
}
