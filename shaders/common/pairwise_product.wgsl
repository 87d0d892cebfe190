// One layer's 4 x 4 tile of x{{L}} w{{L}} for linear/pairwise_layers
// (included once per layer, L = a or b, as x{{L}} and w{{L}} are bindings).
fn product_{{L}}(k: u32, r: vec4<u32>, c: vec4<u32>) -> array<vec4<f32>, 4> {
    var acc = array<vec4<f32>, 4>(vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0), vec4<f32>(0.0));
    for (var q = 0u; q < k; q++) {
        let row = q * params.n;
        let wv = vec4<f32>(w{{L}}[row + c.x], w{{L}}[row + c.y], w{{L}}[row + c.z], w{{L}}[row + c.w]);
        for (var i = 0u; i < 4u; i++) {
            acc[i] += x{{L}}[r[i] * k + q] * wv;
        }
    }
    return acc;
}
