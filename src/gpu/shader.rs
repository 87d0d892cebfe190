//! WGSL sources: one file per kernel under `shaders/`, embedded at compile
//! time, with `#include "common/..."` lines and a few named `{{PLACEHOLDERS}}`
//! (workgroup size, transposes) filled in before compilation; and naga
//! reflection, so bind group layouts and workgroup sizes are read from the
//! shader instead of being repeated by hand.

use crate::error::{Error, Result};

/// An embedded WGSL kernel: its name (the path under `shaders/` without
/// `.wgsl`, also the name of its CPU twin) and source.
#[derive(Debug, Clone, Copy)]
pub struct ShaderDef {
    pub name: &'static str,
    pub source: &'static str,
}

macro_rules! shaders {
    ($($path:literal),* $(,)?) => {
        /// Every kernel shader, for validation and lookup by name.
        pub const KERNELS: &[ShaderDef] = &[
            $(ShaderDef { name: $path, source: include_str!(concat!("../../shaders/", $path, ".wgsl")) }),*
        ];
    };
}

shaders!(
    "linear/matmul",
    "linear/matmul_vec4",
    "linear/matmul_wide",
    "linear/activation_backward",
    "linear/linear_backward",
    "linear/linear_backward_vec4",
    "linear/mlp_forward",
    "linear/pairwise_layers",
    "linear/pairwise_layers_vec4",
    "conv/conv_bank_forward",
    "conv/conv_bank_forward_parallel",
    "conv/conv_bank_backward_filter",
    "conv/conv_bank_backward_input",
    "elementwise/highway_forward",
    "elementwise/highway_backward",
    "elementwise/pairwise_forward",
    "elementwise/pairwise_backward",
    "elementwise/copy_cols",
    "elementwise/copy_cols_many",
    "elementwise/copy_u32",
    "elementwise/dropout",
    "elementwise/minimum",
    "elementwise/add_clamp",
    "elementwise/minimum_backward",
    "elementwise/add_exp_scaled",
    "lstm/cell_forward",
    "lstm/cell_backward",
    "lstm/select_last",
    "lstm/inject_grad",
    "loss/mse_loss",
    "loss/kl_normal",
    "loss/reparam_forward",
    "loss/kl_reparam",
    "loss/reparam_backward",
    "loss/td_target",
    "policy/squashed_gaussian_forward",
    "policy/squashed_gaussian_backward",
    "policy/gaussian_log_prob",
    "policy/gaussian_log_prob_backward",
    "policy/clipped_surrogate",
    "policy/entropy_temperature",
    "random/rng_fill",
    "replay/gather_windows",
    "optim/adam",
    "optim/counter_increment",
    "optim/counter_increment_many",
    "optim/adam_many",
    "optim/polyak",
    "reduce/fill",
    "reduce/sum_rows",
    "reduce/sum_all",
);

macro_rules! common {
    ($($path:literal),* $(,)?) => {
        /// Shared WGSL pieces that kernels `#include`.
        const COMMON: &[ShaderDef] = &[
            $(ShaderDef { name: $path, source: include_str!(concat!("../../shaders/", $path)) }),*
        ];
    };
}

common!(
    "common/rng.wgsl",
    "common/index.wgsl",
    "common/lstm_lengths.wgsl",
    "common/matmul_epilogue.wgsl",
    "common/adam_bias.wgsl",
    "common/kl_element.wgsl",
    "common/conv_forward_groups.wgsl",
    "common/mlp_layer.wgsl",
    "common/adam_set.wgsl",
    "common/adam_bindings.wgsl",
    "common/copy_cols_slot.wgsl",
    "common/pairwise_product.wgsl",
    "common/pairwise_product_vec4.wgsl",
    "common/linear_backward_params.wgsl",
);

/// Default workgroup size of 1-D kernels (a power of two: the reductions need it).
pub const WORKGROUP_SIZE: u32 = 256;

/// Looks a kernel up by name.
pub fn kernel_def(name: &str) -> Result<ShaderDef> {
    KERNELS
        .iter()
        .copied()
        .find(|def| def.name == name)
        .ok_or_else(|| Error::Shader { name: name.into(), message: "no such kernel".into() })
}

/// Define that turns every `var<storage, read>` into `read_write` (for a dispatch that binds one buffer both ways).
pub const ALL_READ_WRITE: &str = "ALL_READ_WRITE";

/// Tile edge of the matmul kernels (their `TILE_X` and `TILE_Y`).
pub const MATMUL_TILE: u32 = 8;

/// The defines kernel `name`'s constructor passes (`kernels::*`), one list
/// per variant it can ask for.
fn constructor_defines(name: &str) -> Vec<Vec<(&'static str, String)>> {
    let matmul = |transposes: &[(bool, bool)]| -> Vec<Vec<(&'static str, String)>> {
        transposes
            .iter()
            .map(|&(a, b)| {
                vec![
                    ("TRANS_A", a.to_string()),
                    ("TRANS_B", b.to_string()),
                    ("TILE_X", MATMUL_TILE.to_string()),
                    ("TILE_Y", MATMUL_TILE.to_string()),
                ]
            })
            .collect()
    };
    let every_transpose = [(false, false), (true, false), (false, true), (true, true)];
    match name {
        "linear/matmul" | "linear/matmul_vec4" => matmul(&every_transpose),
        // Chosen for forward products only (`kernels::dense::matmul_kernel_for`).
        "linear/matmul_wide" => matmul(&[(false, false)]),
        "reduce/sum_rows" | "conv/conv_bank_forward" | "conv/conv_bank_forward_parallel" => {
            vec![vec![("WG", "64".into())]]
        }
        // A batch, and a few rows (`kernels::dense::mlp_forward_workgroup`).
        "linear/mlp_forward" => vec![vec![("WG", "64".into())], vec![("WG", "256".into())]],
        _ => vec![vec![]],
    }
}

/// Every variant of kernel `name` the host can request: each of its
/// constructor's define lists, alone, with [`ALL_READ_WRITE`] (a dispatch
/// binding one buffer both ways), with [`SEEDS`] (seeds in one dispatch) and
/// with both, in that order. `Gpu::kernel` refuses any other, so this list is
/// what the portability tests translate for every backend.
pub fn variants(name: &str) -> Vec<Vec<(&'static str, String)>> {
    let mut all = Vec::new();
    for base in constructor_defines(name) {
        for (read_write, seeds) in [(false, false), (true, false), (false, true), (true, true)] {
            let mut defines = base.clone();
            if read_write {
                defines.push((ALL_READ_WRITE, "1".into()));
            }
            if seeds {
                defines.push((SEEDS, "1".into()));
            }
            all.push(defines);
        }
    }
    all
}

/// Resolves includes and fills placeholders. `WG` defaults to [`WORKGROUP_SIZE`];
/// `defines` adds or overrides others. Any placeholder left unfilled is an error.
pub fn compose(def: &ShaderDef, defines: &[(&str, String)]) -> Result<String> {
    let mut text = String::with_capacity(def.source.len() + 2048);
    for line in def.source.lines() {
        if let Some(rest) = line.trim().strip_prefix("#include") {
            // `#include "common/x.wgsl" K=v ...`: the file, with `{{K}}` filled by v
            // (a template included once per slot, as for kernels with one binding per slot).
            let mut words = rest.split_whitespace();
            let path = words.next().unwrap_or("").trim_matches('"');
            let common = COMMON
                .iter()
                .find(|c| c.name == path)
                .ok_or_else(|| Error::Shader { name: def.name.into(), message: format!("unknown include {path:?}") })?;
            let mut source = common.source.to_string();
            for word in words {
                let (key, value) = word.split_once('=').ok_or_else(|| Error::Shader {
                    name: def.name.into(),
                    message: format!("include argument {word:?} of {path:?} is not KEY=value"),
                })?;
                source = source.replace(&format!("{{{{{key}}}}}"), value);
            }
            text.push_str(&source);
        } else {
            text.push_str(line);
        }
        text.push('\n');
    }
    let mut filled = vec![("WG", WORKGROUP_SIZE.to_string())];
    for (key, value) in defines {
        filled.retain(|(k, _)| k != key);
        filled.push((key, value.clone()));
    }
    for (key, value) in &filled {
        text = text.replace(&format!("{{{{{key}}}}}"), value);
    }
    if defines.iter().any(|(k, _)| *k == ALL_READ_WRITE) {
        text = text.replace("var<storage, read>", "var<storage, read_write>");
    }
    if defines.iter().any(|(k, _)| *k == SEEDS) {
        text = seed_batched(def.name, &text)?;
    }
    if let Some(pos) = text.find("{{") {
        let end = text[pos..].find("}}").map_or(text.len(), |e| pos + e + 2);
        return Err(Error::Shader {
            name: def.name.into(),
            message: format!("placeholder {} was not filled", &text[pos..end]),
        });
    }
    Ok(text)
}

/// Define that makes a kernel's seed-batched variant ([`seed_batched`]).
pub const SEEDS: &str = "SEEDS";

/// A kernel's seed-batched variant: one dispatch runs it for several seeds,
/// each on its own copy of every tensor, the seed being the workgroup's z.
/// The composed source is rewritten, so that every kernel gets the variant
/// without a line of its own:
/// - `params` (binding 0) becomes one `Params` per seed, a storage array,
///   copied at the start into a workgroup variable of the old name (which
///   naga's uniformity analysis treats as uniform, as it did the uniform);
/// - every index into a storage binding `x[i]` becomes `x[seed_off_x__ + (i)]`,
///   the offset of this seed's copy within the bound range, read from a
///   table bound last (`seed_offsets__`: for each seed, one offset per
///   storage binding, in the binding's elements).
///
/// The kernel's own bindings keep their numbers; it must not use the
/// workgroup grid's z itself.
pub fn seed_batched(name: &str, text: &str) -> Result<String> {
    let err =
        |message: String| Error::Shader { name: name.into(), message: format!("seed-batched variant: {message}") };
    // Storage bindings, by binding number, and the params uniform.
    let mut storage: Vec<(u32, String)> = Vec::new();
    let mut params_type = None;
    let mut out = String::with_capacity(text.len() + 1024);
    for line in text.lines() {
        let decl = line.split("//").next().unwrap_or("");
        if let Some(rest) = decl.split("var<uniform>").nth(1) {
            let (var, ty) = rest.trim().trim_end_matches(';').split_once(':').ok_or_else(|| err(line.into()))?;
            if var.trim() != "params" {
                return Err(err(format!("the uniform must be `params`, found {:?}", var.trim())));
            }
            params_type = Some(ty.trim().to_string());
            out.push_str(&format!(
                "@group(0) @binding(0) var<storage, read> seed_params__: array<{0}>;\nvar<workgroup> params: {0};\n",
                ty.trim()
            ));
            continue;
        }
        if let Some(rest) = decl.split("var<storage").nth(1) {
            let binding = decl
                .split("@binding(")
                .nth(1)
                .and_then(|b| b.split(')').next())
                .and_then(|b| b.trim().parse::<u32>().ok())
                .ok_or_else(|| err(format!("no binding number in {line:?}")))?;
            let var = rest.split_once('>').map(|(_, v)| v).unwrap_or("").split(':').next().unwrap_or("").trim();
            storage.push((binding, var.to_string()));
        }
        out.push_str(decl);
        out.push('\n');
    }
    if params_type.is_none() {
        return Err(err("binding 0 must be the `params` uniform".into()));
    }
    if storage.is_empty() {
        return Err(err("the kernel binds no storage buffer".into()));
    }
    storage.sort();
    let table_binding = storage.last().map_or(1, |(b, _)| b + 1);
    let names: Vec<&str> = storage.iter().map(|(_, n)| n.as_str()).collect();
    let mut text = rewrite_indexing(&out, &names);
    // The table, the offsets and the prologue at the start of `main`.
    let mut decls = format!("@group(0) @binding({table_binding}) var<storage, read> seed_offsets__: array<u32>;\n");
    for n in &names {
        decls.push_str(&format!("var<workgroup> seed_off_{n}__: u32;\n"));
    }
    text.push_str(&decls);
    let main = text.find("fn main(").ok_or_else(|| err("no fn main".into()))?;
    let open = main + "fn main".len();
    let close = matching(&text, open, '(', ')').ok_or_else(|| err("unclosed fn main(".into()))?;
    let args = text[open + 1..close].to_string();
    let builtin = |which: &str| {
        args.split(',')
            .find(|a| a.contains(&format!("@builtin({which})")))
            .map(|a| a.split(')').nth(1).unwrap_or("").split(':').next().unwrap_or("").trim().to_string())
    };
    let mut extra = Vec::new();
    let wid = builtin("workgroup_id").unwrap_or_else(|| {
        extra.push("@builtin(workgroup_id) seed_wid__: vec3<u32>");
        "seed_wid__".into()
    });
    let lid = builtin("local_invocation_index").unwrap_or_else(|| {
        extra.push("@builtin(local_invocation_index) seed_lid__: u32");
        "seed_lid__".into()
    });
    let mut new_args = args.trim().trim_end_matches(',').to_string();
    for e in extra {
        if !new_args.is_empty() {
            new_args.push_str(", ");
        }
        new_args.push_str(e);
    }
    text.replace_range(open + 1..close, &new_args);
    let body = text[open..].find('{').ok_or_else(|| err("fn main has no body".into()))? + open + 1;
    let mut prologue = format!("\n    if ({lid} == 0u) {{\n");
    prologue.push_str(&format!("        params = seed_params__[{wid}.z];\n"));
    for (i, n) in names.iter().enumerate() {
        prologue.push_str(&format!("        seed_off_{n}__ = seed_offsets__[{wid}.z * {}u + {i}u];\n", names.len()));
    }
    prologue.push_str("    }\n    workgroupBarrier();\n");
    text.insert_str(body, &prologue);
    Ok(text)
}

/// `text` with every index into one of `names`, `x[i]`, made `x[seed_off_x__ + (i)]`
/// (nested indices too).
fn rewrite_indexing(text: &str, names: &[&str]) -> String {
    let bytes = text.as_bytes();
    let ident = |c: u8| c.is_ascii_alphanumeric() || c == b'_' || c == b'.';
    let mut out = String::with_capacity(text.len() * 2);
    let mut i = 0;
    while i < text.len() {
        let hit = (i == 0 || !ident(bytes[i - 1]))
            .then(|| names.iter().find(|n| text[i..].starts_with(&format!("{n}["))))
            .flatten();
        match hit {
            Some(n) => {
                let open = i + n.len();
                let close = matching(text, open, '[', ']').unwrap_or(text.len() - 1);
                out.push_str(&format!("{n}[seed_off_{n}__ + ("));
                out.push_str(&rewrite_indexing(&text[open + 1..close], names));
                out.push_str(")]");
                i = close + 1;
            }
            None => {
                let c = text[i..].chars().next().expect("in bounds");
                out.push(c);
                i += c.len_utf8();
            }
        }
    }
    out
}

/// The position of the bracket closing the one at `open`.
fn matching(text: &str, open: usize, left: char, right: char) -> Option<usize> {
    let mut depth = 0usize;
    for (i, c) in text[open..].char_indices() {
        if c == left {
            depth += 1;
        } else if c == right {
            depth -= 1;
            if depth == 0 {
                return Some(open + i);
            }
        }
    }
    None
}

/// What a binding of group 0 is, as the shader declares it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BindingKind {
    /// `var<uniform>` of this many bytes.
    Uniform { size: u32 },
    /// `var<storage, read>` (`read_only`) or `var<storage, read_write>`.
    Storage { read_only: bool },
}

/// What naga tells us about a composed kernel.
#[derive(Debug, Clone)]
pub struct Reflection {
    pub workgroup_size: [u32; 3],
    /// Bindings of group 0, sorted by binding index, which must run 0, 1, 2, ...
    pub bindings: Vec<BindingKind>,
    /// Bytes of `var<workgroup>` memory.
    pub workgroup_memory: u32,
    /// Each binding's array element stride in bytes (0 for a binding that is not an array).
    pub element_strides: Vec<u32>,
}

/// Parses and validates composed WGSL with naga (no adapter needed) and
/// reflects the `main` entry point's workgroup size and bindings.
pub fn reflect(name: &str, wgsl: &str) -> Result<Reflection> {
    let module = naga::front::wgsl::parse_str(wgsl)
        .map_err(|e| Error::Shader { name: name.into(), message: e.emit_to_string(wgsl) })?;
    let mut validator =
        naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty());
    validator.validate(&module).map_err(|e| Error::Shader {
        name: name.into(),
        message: format!("validation failed: {}", e.emit_to_string(wgsl)),
    })?;
    let entry = module
        .entry_points
        .iter()
        .find(|ep| ep.name == "main" && ep.stage == naga::ShaderStage::Compute)
        .ok_or_else(|| Error::Shader { name: name.into(), message: "no @compute fn main".into() })?;

    let mut layouter = naga::proc::Layouter::default();
    layouter.update(module.to_ctx()).map_err(|e| Error::Shader { name: name.into(), message: e.to_string() })?;

    let mut bindings: Vec<(u32, BindingKind, u32)> = Vec::new();
    let mut workgroup_memory = 0u32;
    for (_, var) in module.global_variables.iter() {
        match var.space {
            naga::AddressSpace::WorkGroup => workgroup_memory += layouter[var.ty].size,
            naga::AddressSpace::Uniform | naga::AddressSpace::Storage { .. } => {
                let binding = var.binding.as_ref().ok_or_else(|| Error::Shader {
                    name: name.into(),
                    message: format!("global {:?} has no binding", var.name),
                })?;
                if binding.group != 0 {
                    return Err(Error::Shader { name: name.into(), message: "only bind group 0 is used".into() });
                }
                let kind = match var.space {
                    naga::AddressSpace::Uniform => BindingKind::Uniform { size: layouter[var.ty].size },
                    naga::AddressSpace::Storage { access } => {
                        BindingKind::Storage { read_only: !access.contains(naga::StorageAccess::STORE) }
                    }
                    _ => unreachable!(),
                };
                let stride = match module.types[var.ty].inner {
                    naga::TypeInner::Array { stride, .. } => stride,
                    _ => 0,
                };
                bindings.push((binding.binding, kind, stride));
            }
            _ => {}
        }
    }
    bindings.sort_by_key(|(b, _, _)| *b);
    for (i, (b, _, _)) in bindings.iter().enumerate() {
        if *b as usize != i {
            return Err(Error::Shader {
                name: name.into(),
                message: format!("bindings must be numbered 0..n, found {b} at position {i}"),
            });
        }
    }
    Ok(Reflection {
        workgroup_size: entry.workgroup_size,
        element_strides: bindings.iter().map(|(_, _, s)| *s).collect(),
        bindings: bindings.into_iter().map(|(_, k, _)| k).collect(),
        workgroup_memory,
    })
}

/// `wgsl` (a composed kernel) as SPIR-V whose every index into a storage
/// or uniform buffer is clamped into range, as Metal and DX12 treat reads out of
/// bounds, where wgpu's Vulkan path reads zero and skips the write: a
/// context that clamps (`GpuContext::clamping_out_of_bounds`) runs this, to
/// show that no kernel's result relies on out-of-bounds reads being zero.
pub fn spirv_clamped(name: &str, wgsl: &str) -> Result<Vec<u32>> {
    use naga::back::spv;
    use naga::proc::{BoundsCheckPolicies, BoundsCheckPolicy};
    let fail = |message: String| Error::Shader { name: name.into(), message };
    let module = naga::front::wgsl::parse_str(wgsl).map_err(|e| fail(e.emit_to_string(wgsl)))?;
    let info = naga::valid::Validator::new(naga::valid::ValidationFlags::all(), naga::valid::Capabilities::empty())
        .validate(&module)
        .map_err(|e| fail(format!("validation failed: {}", e.emit_to_string(wgsl))))?;
    // Buffers as Metal and DX12 bound them; arrays in workgroup and
    // function memory keep wgpu's checks (reads of zero, writes skipped).
    let policies = BoundsCheckPolicies {
        buffer: BoundsCheckPolicy::Restrict,
        index: BoundsCheckPolicy::ReadZeroSkipWrite,
        ..Default::default()
    };
    let options = spv::Options { bounds_check_policies: policies, ..Default::default() };
    let pipeline = spv::PipelineOptions { shader_stage: naga::ShaderStage::Compute, entry_point: "main".into() };
    spv::write_vec(&module, &info, &options, Some(&pipeline)).map_err(|e| fail(format!("SPIR-V: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn unknown_placeholder_is_an_error() {
        let def = ShaderDef { name: "test", source: "const X: u32 = {{NOPE}};" };
        let err = compose(&def, &[]).unwrap_err().to_string();
        assert!(err.contains("{{NOPE}}"), "{err}");
    }

    #[test]
    fn unknown_include_is_an_error() {
        let def = ShaderDef { name: "test", source: "#include \"common/nope.wgsl\"" };
        assert!(compose(&def, &[]).unwrap_err().to_string().contains("unknown include"));
    }
}
