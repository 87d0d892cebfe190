// The uniform of the LSTM true-length kernels (select_last, inject_grad) and
// the step holding a row's last valid window step: the sequence covers the
// window in `steps` equal parts, so a window of `len` valid steps ends at
// step ceil(len * steps / window) - 1, at least 0.
struct Params { batch: u32, hidden: u32, steps: u32, window: u32, t: u32, accumulate: u32, stride: u32, _p0: u32 }
@group(0) @binding(0) var<uniform> params: Params;

fn last_step(len: u32) -> u32 {
    let covered = (len * params.steps + params.window - 1u) / params.window;
    return clamp(covered, 1u, params.steps) - 1u;
}
