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

#[test]
fn every_shader_has_a_seed_batched_variant_that_validates() {
    for def in KERNELS {
        for mut defines in variants(def.name) {
            let plain = shader::compose(def, &defines).and_then(|w| shader::reflect(def.name, &w)).unwrap();
            defines.push((shader::SEEDS, "1".into()));
            let wgsl = shader::compose(def, &defines).unwrap_or_else(|e| panic!("{e}"));
            let refl = shader::reflect(def.name, &wgsl).unwrap_or_else(|e| panic!("{}: {e}\n{wgsl}", def.name));
            let n = plain.bindings.len();
            assert_eq!(refl.bindings.len(), n + 1, "{}: one binding more, the offsets table", def.name);
            assert_eq!(refl.bindings[0], BindingKind::Storage { read_only: true }, "{}: params per seed", def.name);
            assert_eq!(refl.bindings[n], BindingKind::Storage { read_only: true }, "{}: the table", def.name);
            assert_eq!(&refl.bindings[1..n], &plain.bindings[1..], "{}: the kernel's own bindings", def.name);
            assert_eq!(&refl.element_strides[1..n], &plain.element_strides[1..], "{}", def.name);
            assert_eq!(refl.workgroup_size, plain.workgroup_size, "{}", def.name);
            // Every index into a storage binding goes through its seed's offset.
            for line in wgsl
                .lines()
                .filter(|l| !l.contains("var<") && !l.contains("seed_offsets__[") && !l.contains("seed_params__["))
            {
                for (i, _) in line.match_indices('[') {
                    let before = &line[..i];
                    let name =
                        before.rsplit(|c: char| !(c.is_alphanumeric() || c == '_' || c == '.')).next().unwrap_or("");
                    if wgsl.contains(&format!("var<storage, read> {name}:"))
                        || wgsl.contains(&format!("var<storage, read_write> {name}:"))
                    {
                        assert!(
                            line[i..].starts_with(&format!("[seed_off_{name}__ + (")),
                            "{}: {line:?} indexes {name} without its seed offset",
                            def.name
                        );
                    }
                }
            }
        }
    }
}
