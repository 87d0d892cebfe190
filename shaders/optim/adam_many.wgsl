// optim/adam over up to four parameter sets in one dispatch (see
// `nn::fusion`): invocation i updates the set whose range of the flattened
// parameters holds it, with that set's settings and step counter. Tensors
// are offsets into one bound range of the arena.
#include "common/index.wgsl"

struct Set {
    param: u32, grad: u32, m: u32, v: u32,
    len: u32, counter_slot: u32, first: u32, _p0: u32,
    lr: f32, beta1: f32, beta2: f32, eps: f32,
    log_beta1: f32, log_beta2: f32, _p1: f32, _p2: f32,
}
struct Params { count: u32, total: u32, _p0: u32, _p1: u32, sets: array<Set, 4> }
@group(0) @binding(0) var<uniform> params: Params;
@group(0) @binding(1) var<storage, read> counters: array<u32>;
@group(0) @binding(2) var<storage, read_write> data: array<f32>;

#include "common/adam_bias.wgsl"

@compute @workgroup_size({{WG}})
fn main(@builtin(global_invocation_id) gid: vec3<u32>, @builtin(num_workgroups) groups: vec3<u32>) {
    let i = linear_index(gid, groups);
    if (i >= params.total) { return; }
    var k = 0u;
    for (var j = 1u; j < params.count; j++) {
        if (i >= params.sets[j].first) { k = j; }
    }
    let s = params.sets[k];
    let e = i - s.first;
    let t = f32(max(counters[s.counter_slot], 1u));
    let g = data[s.grad + e];
    let m_new = s.beta1 * data[s.m + e] + (1.0 - s.beta1) * g;
    let v_new = s.beta2 * data[s.v + e] + (1.0 - s.beta2) * g * g;
    data[s.m + e] = m_new;
    data[s.v + e] = v_new;
    let m_hat = m_new / one_minus_pow(s.log_beta1, t);
    let v_hat = v_new / one_minus_pow(s.log_beta2, t);
    data[s.param + e] = data[s.param + e] - s.lr * m_hat / (sqrt(v_hat) + s.eps);
}
