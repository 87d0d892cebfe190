// Bias-corrected Adam (Kingma & Ba; PyTorch's formulation) over one whole
// parameter set in one dispatch: p -= lr * m_hat / (sqrt(v_hat) + eps).
// t is read from the counters buffer (incremented by counter_increment first).
#include "common/index.wgsl"

// log_beta1/2 = ln(beta), computed in f64 on the host (see common/adam_bias.wgsl).
struct Params { len: u32, counter_slot: u32, lr: f32, beta1: f32, beta2: f32, eps: f32, log_beta1: f32, log_beta2: f32 }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read> grad: array<f32>;
@group(0) @binding(3) var<storage, read_write> param: array<f32>;
@group(0) @binding(4) var<storage, read_write> m: array<f32>;
@group(0) @binding(5) var<storage, read_write> v: array<f32>;

#include "common/adam_bias.wgsl"

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.len) { return; }
    let t = f32(max(counters[params.counter_slot], 1u));
    let g = grad[i];
    let m_new = params.beta1 * m[i] + (1.0 - params.beta1) * g;
    let v_new = params.beta2 * v[i] + (1.0 - params.beta2) * g * g;
    m[i] = m_new;
    v[i] = v_new;
    let m_hat = m_new / one_minus_pow(params.log_beta1, t);
    let v_hat = v_new / one_minus_pow(params.log_beta2, t);
    param[i] = param[i] - params.lr * m_hat / (sqrt(v_hat) + params.eps);
}
