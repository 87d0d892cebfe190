// One layer's rows r times four output columns of x{{L}} w{{L}} for
// linear/pairwise_layers_vec4 (included once per layer, L = a or b, as
// x{{L}} and w{{L}} are bindings); everything in vec4s.
fn product_{{L}}(k: u32, r: vec4<u32>, col4: u32) -> array<vec4<f32>, 4> {
    let n4 = params.n / 4u;
    let k4 = k / 4u;
    var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var q = 0u; q < k4; q++) {
        let b0 = w{{L}}[(4u * q) * n4 + col4];
        let b1 = w{{L}}[(4u * q + 1u) * n4 + col4];
        let b2 = w{{L}}[(4u * q + 2u) * n4 + col4];
        let b3 = w{{L}}[(4u * q + 3u) * n4 + col4];
        for (var i = 0u; i < 4u; i++) {
            let av = x{{L}}[r[i] * k4 + q];
            acc[i] += av.x * b0 + av.y * b1 + av.z * b2 + av.w * b3;
        }
    }
    return acc;
}
