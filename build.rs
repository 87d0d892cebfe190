//! Adds the MuJoCo library folder (the one mujoco-rs links against, set in
//! .cargo/config.toml or by the user) as an rpath, so `vdfp-gpu`, the tests and
//! the benches find `libmujoco.so` at run time without LD_LIBRARY_PATH; and
//! embeds the git commit the binary is built from (`VDFP_GIT_COMMIT`, with
//! `-dirty` when tracked files differ from it), which every run's `run.json`
//! records; and collects the config structs' field doc comments into
//! `$OUT_DIR/config_docs.rs`, which `--print-config --explain` and
//! docs/configuration.md print beside each key.
fn main() {
    embed_git_commit();
    collect_config_docs();
    println!("cargo:rerun-if-env-changed=MUJOCO_DYNAMIC_LINK_DIR");
    if let Ok(dir) = std::env::var("MUJOCO_DYNAMIC_LINK_DIR") {
        let dir = std::fs::canonicalize(&dir).unwrap_or_else(|_| dir.into());
        if !dir.join("libmujoco.so").exists() && cfg!(target_os = "linux") {
            println!("cargo:warning=no libmujoco.so in {} (run scripts/setup.sh first)", dir.display());
        }
        println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display());
    }
}

fn embed_git_commit() {
    for path in [".git/HEAD", ".git/refs/heads", ".git/packed-refs", ".git/index"] {
        if std::path::Path::new(path).exists() {
            println!("cargo:rerun-if-changed={path}");
        }
    }
    let git = |args: &[&str]| {
        std::process::Command::new("git")
            .args(args)
            .output()
            .ok()
            .filter(|o| o.status.success())
            .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    let commit = match git(&["rev-parse", "HEAD"]) {
        Some(hash) if !hash.is_empty() => {
            // --no-optional-locks: a status that refreshed .git/index would touch it and rerun this script next time.
            let dirty = git(&["--no-optional-locks", "status", "--porcelain", "--untracked-files=no"])
                .is_some_and(|s| !s.is_empty());
            if dirty { format!("{hash}-dirty") } else { hash }
        }
        _ => "unknown".to_string(),
    };
    println!("cargo:rustc-env=VDFP_GIT_COMMIT={commit}");
}

/// The files holding the config sections' structs, and those structs.
const CONFIG_SOURCES: [&str; 8] = [
    "src/config.rs",
    "src/env/task.rs",
    "src/algo/config/vdfp.rs",
    "src/algo/config/ddpg.rs",
    "src/algo/config/ddsr.rs",
    "src/algo/config/td3.rs",
    "src/algo/config/sac.rs",
    "src/algo/config/policy_gradient.rs",
];
const CONFIG_STRUCTS: [&str; 10] = [
    "RunConfig",
    "EnvConfig",
    "RunSettings",
    "TaskOverrides",
    "VdfpConfig",
    "DdpgConfig",
    "DdsrConfig",
    "Td3Config",
    "SacConfig",
    "PolicyGradientConfig",
];

/// `(struct, field, doc)` for every `pub` field of the config structs: the
/// `///` lines above it joined into one paragraph, intra-doc links as plain code.
fn collect_config_docs() {
    let mut entries = Vec::new();
    for path in CONFIG_SOURCES {
        println!("cargo:rerun-if-changed={path}");
        let text = std::fs::read_to_string(path).unwrap_or_default();
        let (mut current, mut doc): (Option<&str>, Vec<String>) = (None, Vec::new());
        for line in text.lines() {
            if let Some(name) = line.strip_prefix("pub struct ").and_then(|rest| rest.strip_suffix(" {")) {
                current = CONFIG_STRUCTS.iter().copied().find(|s| *s == name);
                doc.clear();
                continue;
            }
            let Some(name) = current else { continue };
            let line = line.trim();
            if line == "}" {
                current = None;
            } else if let Some(text) = line.strip_prefix("///") {
                doc.push(text.trim().to_string());
            } else if let Some(field) = line.strip_prefix("pub ").and_then(|rest| rest.split(':').next()) {
                let joined = doc.join(" ").replace("[`", "`").replace("`]", "`");
                entries.push(format!("    ({name:?}, {field:?}, {joined:?}),"));
                doc.clear();
            } else if !line.starts_with("#[") {
                doc.clear();
            }
        }
    }
    let out = std::path::Path::new(&std::env::var("OUT_DIR").expect("cargo sets OUT_DIR")).join("config_docs.rs");
    let code = format!(
        "/// (struct, field, doc) of every config key, from the doc comments (build.rs).\npub const CONFIG_DOCS: &[(&str, &str, &str)] = &[\n{}\n];\n",
        entries.join("\n")
    );
    std::fs::write(out, code).expect("writing config_docs.rs");
}
