// Counter-based random numbers: a pure function of (seed, stream, counter, index),
// so any invocation draws its own number without state, and src/kernels/rng.rs
// draws the very same u32s on the CPU. Hash: pcg4d (Jarzynski & Olano, "Hash
// Functions for GPU Rendering", JCGT 2020), u32 wrapping arithmetic only.

fn rng_pcg4d(key: vec4<u32>) -> vec4<u32> {
    var v = key * 1664525u + vec4<u32>(1013904223u);
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    v = v ^ (v >> vec4<u32>(16u));
    v.x += v.y * v.w;
    v.y += v.z * v.x;
    v.z += v.x * v.y;
    v.w += v.y * v.z;
    return v;
}

// Uniform in [0, 1): the top 24 bits, exactly representable in f32.
fn rng_uniform(seed: u32, stream: u32, counter: u32, index: u32) -> f32 {
    let h = rng_pcg4d(vec4<u32>(seed, stream, counter, index));
    return f32(h.x >> 8u) * (1.0 / 16777216.0);
}

// Standard normal by Box-Muller on two 24-bit uniforms; u1 is in (0, 1] so log is finite.
fn rng_normal(seed: u32, stream: u32, counter: u32, index: u32) -> f32 {
    let h = rng_pcg4d(vec4<u32>(seed, stream, counter, index));
    let u1 = f32((h.x >> 8u) + 1u) * (1.0 / 16777216.0);
    let u2 = f32(h.y >> 8u) * (1.0 / 16777216.0);
    return sqrt(-2.0 * log(u1)) * cos(6.283185307179586 * u2);
}
