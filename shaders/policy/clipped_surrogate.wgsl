// PPO's clipped surrogate loss and its gradient w.r.t. the new log-probs, in
// one workgroup (fixed-order reduction):
//   r = exp(logp - logp_old)
//   loss[0] = -mean_i min(r A, clamp(r, 1 - clip, 1 + clip) A)
//   dlogp[i] = -r A / n where the unclipped term is the minimum, else 0
//   clipped[0] = fraction of rows where the clipped term is the smaller
// clip = f32::MAX never clips: -mean r A, whose gradient at r = 1 is A2C's.
struct Params { len: u32, clip: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> logp: array<f32>;
@group(0) @binding(2) var<storage, read> logp_old: array<f32>;
@group(0) @binding(3) var<storage, read> advantage: array<f32>;
@group(0) @binding(4) var<storage, read_write> dlogp: array<f32>;
@group(0) @binding(5) var<storage, read_write> loss: array<f32>;
@group(0) @binding(6) var<storage, read_write> clipped: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;
var<workgroup> partial_clipped: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    let inv_len = 1.0 / f32(params.len);
    var acc = 0.0;
    var acc_clipped = 0.0;
    for (var i = lid; i < params.len; i += {{WG}}u) {
        let r = exp(logp[i] - logp_old[i]);
        let adv = advantage[i];
        let plain = r * adv;
        let clipped_term = clamp(r, 1.0 - params.clip, 1.0 + params.clip) * adv;
        if (plain <= clipped_term) {
            dlogp[i] = -plain * inv_len;
            acc += plain;
        } else {
            dlogp[i] = 0.0;
            acc += clipped_term;
            acc_clipped += 1.0;
        }
    }
    partial[lid] = acc;
    partial_clipped[lid] = acc_clipped;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) {
            partial[lid] += partial[lid + stride];
            partial_clipped[lid] += partial_clipped[lid + stride];
        }
        workgroupBarrier();
    }
    if (lid == 0u) {
        loss[0] = -partial[0] * inv_len;
        clipped[0] = partial_clipped[0] * inv_len;
    }
}
