//! Parse and validate every `shaders/*.wgsl` with naga, so a shader error fails the build with
//! its source spans instead of surfacing at run time as a wgpu panic.

use std::path::Path;

fn main() {
    let dir = Path::new("shaders");
    println!("cargo::rerun-if-changed=shaders");
    let mut paths: Vec<_> = match std::fs::read_dir(dir) {
        Ok(entries) => entries
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "wgsl"))
            .collect(),
        Err(e) => {
            println!("cargo::error=cannot read {}: {e}", dir.display());
            return;
        }
    };
    paths.sort();
    let mut failed = false;
    for path in &paths {
        println!("cargo::rerun-if-changed={}", path.display());
        let name = path.display().to_string();
        let source = match std::fs::read_to_string(path) {
            Ok(s) => s,
            Err(e) => {
                println!("cargo::error=cannot read {name}: {e}");
                failed = true;
                continue;
            }
        };
        let report = match naga::front::wgsl::parse_str(&source) {
            Err(e) => Some(e.emit_to_string_with_path(&source, &name)),
            Ok(module) => {
                // No optional capabilities: the shaders must run on any WebGPU-class adapter.
                let mut validator = naga::valid::Validator::new(
                    naga::valid::ValidationFlags::all(),
                    naga::valid::Capabilities::empty(),
                );
                validator.validate(&module).err().map(|e| e.emit_to_string_with_path(&source, &name))
            }
        };
        if let Some(report) = report {
            eprintln!("{report}");
            println!("cargo::error=shader {name} failed naga validation (see above)");
            failed = true;
        }
    }
    if failed {
        std::process::exit(1);
    }
}
