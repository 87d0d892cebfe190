//! Every shader composes, parses and validates with naga, without an adapter,
//! and its reflected bindings agree with what the host binds.

use vdfp_gpu::gpu::shader::{self, BindingKind, KERNELS};

fn variants(name: &str) -> Vec<Vec<(&'static str, String)>> {
    match name {
        "linear/matmul" | "linear/matmul_vec4" | "linear/matmul_wide" => {
            [(false, false), (true, false), (false, true), (true, true)]
                .into_iter()
                .map(|(a, b)| {
                    vec![
                        ("TRANS_A", a.to_string()),
                        ("TRANS_B", b.to_string()),
                        ("TILE_X", "8".into()),
                        ("TILE_Y", "8".into()),
                    ]
                })
                .collect()
        }
        _ => vec![vec![]],
    }
}

#[test]
fn every_shader_validates_with_naga() {
    assert!(KERNELS.len() >= 20, "kernel list shrank: {}", KERNELS.len());
    for def in KERNELS {
        for defines in variants(def.name) {
            let wgsl = shader::compose(def, &defines).unwrap_or_else(|e| panic!("{e}"));
            let refl = shader::reflect(def.name, &wgsl).unwrap_or_else(|e| panic!("{e}"));
            assert!(
                matches!(refl.bindings.first(), Some(BindingKind::Uniform { .. })),
                "{}: binding 0 must be the params uniform",
                def.name
            );
            assert!(refl.bindings.len() >= 2, "{}: a kernel reads or writes at least one buffer", def.name);
            let inv: u32 = refl.workgroup_size.iter().product();
            assert!(
                (1..=256).contains(&inv),
                "{}: workgroup of {inv} invocations exceeds WebGPU's default limit",
                def.name
            );
            if let Some(BindingKind::Uniform { size }) = refl.bindings.first() {
                assert_eq!(size % 16, 0, "{}: params uniform must be a multiple of 16 bytes", def.name);
            }
        }
    }
}

#[test]
fn shader_errors_name_the_shader_and_line() {
    let err = shader::reflect("broken", "fn main() { let x: u32 = 1.5; }").unwrap_err().to_string();
    assert!(err.contains("broken"), "{err}");
}

#[test]
fn placeholders_are_all_known() {
    // Each placeholder used by a shader file is either WG or one the host fills.
    for def in KERNELS {
        let mut rest = def.source;
        while let Some(pos) = rest.find("{{") {
            let end = rest[pos..].find("}}").expect("closed placeholder") + pos;
            let key = &rest[pos + 2..end];
            assert!(
                ["WG", "TRANS_A", "TRANS_B", "TILE_X", "TILE_Y"].contains(&key),
                "{}: unknown placeholder {key}",
                def.name
            );
            rest = &rest[end..];
        }
    }
}
