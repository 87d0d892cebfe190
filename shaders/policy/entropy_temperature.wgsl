// SAC's automatic entropy tuning over a batch of log-probs, in one workgroup:
//   m = mean_i (logp[i] + target_entropy)
//   loss[0] = -log_alpha m;  dlog_alpha[0] = -m
// (the temperature loss of Haarnoja et al. 2018b on log alpha, with logp
// held constant; the users of alpha read exp(log_alpha) themselves).
struct Params { len: u32, target_entropy: f32, _p0: u32, _p1: u32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> log_alpha: array<f32>;
@group(0) @binding(2) var<storage, read> logp: array<f32>;
@group(0) @binding(3) var<storage, read_write> dlog_alpha: array<f32>;
@group(0) @binding(4) var<storage, read_write> loss: array<f32>;

var<workgroup> partial: array<f32, {{WG}}>;

@compute @workgroup_size({{WG}})
fn main(@builtin(local_invocation_index) lid: u32) {
    var acc = 0.0;
    for (var i = lid; i < params.len; i += {{WG}}u) {
        acc += logp[i] + params.target_entropy;
    }
    partial[lid] = acc;
    workgroupBarrier();
    for (var stride = {{WG}}u / 2u; stride > 0u; stride /= 2u) {
        if (lid < stride) { partial[lid] += partial[lid + stride]; }
        workgroupBarrier();
    }
    if (lid == 0u) {
        let m = partial[0] / f32(params.len);
        loss[0] = -log_alpha[0] * m;
        dlog_alpha[0] = -m;
    }
}
