// Adam's update of element e of set {{K}} of optim/adam_many (included once
// per set, as each set's tensors are bindings p{{K}}, g{{K}}, m{{K}}, v{{K}}).
fn adam_set_{{K}}(s: Set, e: u32, t: f32) {
    let g = g{{K}}[e];
    let m_new = s.beta1 * m{{K}}[e] + (1.0 - s.beta1) * g;
    let v_new = s.beta2 * v{{K}}[e] + (1.0 - s.beta2) * g * g;
    m{{K}}[e] = m_new;
    v{{K}}[e] = v_new;
    let m_hat = m_new / one_minus_pow(s.log_beta1, t);
    let v_hat = v_new / one_minus_pow(s.log_beta2, t);
    p{{K}}[e] = p{{K}}[e] - s.lr * m_hat / (sqrt(v_hat) + s.eps);
}
