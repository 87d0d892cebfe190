// Mean squared error and its gradient, in one workgroup:
//   loss[0] = weight * mean_i (pred[i] - target[i])^2
//   grad[i] = weight * 2 (pred[i] - target[i]) / len
// The loss is a fixed-order tree reduction (deterministic, no atomics).
struct Params { len: u32, weight: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> pred: array<f32>;
@group(0) @binding(2) var<storage, read> target_values: array<f32>;
@group(0) @binding(3) var<storage, read_write> grad: array<f32>;
@group(0) @binding(4) var<storage, read_write> loss: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    let inv_len = 1.0 / f32(params.len);
    var acc = 0.0;
    for (var i = lid; i < params.len; i += {{WG}}u) {
        let d = pred[i] - target_values[i];
        grad[i] = params.weight * 2.0 * d * inv_len;
        acc += d * d;
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { partial[lid] += partial[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) { loss[0] = params.weight * partial[0] * inv_len; }
}
