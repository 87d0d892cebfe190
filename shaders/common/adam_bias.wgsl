// Adam's bias correction, shared by optim/adam and optim/adam_many:
// 1 - beta^t = -expm1(t ln beta), by its series where cancellation would bite.
// ln beta comes from the host in f64: WGSL's pow (exp2 of log2) is only
// accurate to ~2^-21 absolute in log2 near 1, which would make 1 - beta2^t
// (about 1e-3 early on) wrong in the 4th digit.
fn one_minus_pow(log_beta: f32, t: f32) -> f32 {
    let x = t * log_beta;
    if (x > -0.5) {
        return -x * (1.0 + x / 2.0 * (1.0 + x / 3.0 * (1.0 + x / 4.0 * (1.0 + x / 5.0 * (1.0 + x / 6.0 * (1.0 + x / 7.0 * (1.0 + x / 8.0)))))));
    }
    return 1.0 - exp(x);
}
