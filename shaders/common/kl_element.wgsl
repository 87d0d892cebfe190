// One latent element's share of KL(N(mu, sigma) || N(0, I)) with log-sigma
// clipped to [lo, hi] (gradient zero outside, as TF's clip_by_value), and
// its gradients scaled by `scale` (kl_normal and kl_reparam).
struct KlElement { term: f32, dmu: f32, dlog_sigma: f32 }

fn kl_element(m: f32, raw: f32, lo: f32, hi: f32, scale: f32) -> KlElement {
    let l = clamp(raw, lo, hi);
    let var_ = exp(2.0 * l);
    let dlog_sigma = select(0.0, scale * (var_ - 1.0), raw >= lo && raw <= hi);
    return KlElement(0.5 * (m * m + var_ - 1.0 - 2.0 * l), scale * m, dlog_sigma);
}
