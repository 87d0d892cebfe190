// out[0] (+)= scale * sum_i x[i], by one workgroup: each invocation sums a
// strided slice, then a fixed-order tree in workgroup memory. Deterministic.
struct Params { len: u32, scale: f32, accumulate: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> x: array<f32>;
@group(0) @binding(2) var<storage, read_write> out: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var i = lid; i < params.len; i += {{WG}}u) {
        acc += x[i];
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { partial[lid] += partial[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) {
        var result = params.scale * partial[0];
        if (params.accumulate != 0u) { result += out[0]; }
        out[0] = result;
    }
}
