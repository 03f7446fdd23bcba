//! The WGSL sources and their assembly. Each kernel file under `shaders/` names the library
//! files it needs with `// #include NAME` lines (`shaders/lib/NAME.wgsl`: `math`, `paged`,
//! `values`, `grid`, `march`, `reduce`, `occupancy`), pasted ahead of its text in the order listed;
//! a library file's header names the library files it needs, which the kernel lists as well.
//! WGSL cannot pass a storage binding to a function, so library functions refer to module-scope
//! names the kernel declares (its uniform `p`, bindings such as `values_a`/`values_b`, and
//! `occupancy`'s `cell_set`); module-scope names resolve regardless of order, and naga rejects a
//! kernel that lacks one. The kernel names the storage buffers it adds to atomically with
//! `// #include atomics BUF…`; the atomics helpers are generated here in one of
//! two forms: `atomic<f32>` with `atomicAdd` where the adapter has float atomics, or `atomic<u32>`
//! with a compare-exchange loop on the float's bits where it does not (WebGPU's baseline). Every
//! kernel is validated by naga in both forms by a plain unit test, so a shader error is caught on
//! machines without any GPU. Nothing here talks to a device.

use wgpu::naga;

use super::GpuError;

/// One compute kernel: the entry point carries the name of the file and of its CPU twin.
#[derive(Clone, Copy, Debug)]
pub struct Kernel {
    pub name: &'static str,
    pub source: &'static str,
}

macro_rules! kernel {
    ($name:literal) => {
        Kernel { name: $name, source: include_str!(concat!("../../../shaders/", $name, ".wgsl")) }
    };
}

pub const RAY: Kernel = kernel!("ray");
pub const GRID_TRAIN_CHUNK: Kernel = kernel!("grid_train_chunk");
pub const RENDER_CHUNK: Kernel = kernel!("render_chunk");
pub const ADD_TV_GRAD: Kernel = kernel!("add_tv_grad");
pub const CLIP_NORM_F32: Kernel = kernel!("clip_norm_f32");
pub const STEP_SPARSE: Kernel = kernel!("step_sparse");
pub const REFRESH_OCCUPANCY: Kernel = kernel!("refresh_occupancy");
pub const DILATED: Kernel = kernel!("dilated");

/// Every kernel, for pipeline creation and validation.
pub const KERNELS: [Kernel; 8] =
    [RAY, GRID_TRAIN_CHUNK, RENDER_CHUNK, ADD_TV_GRAD, CLIP_NORM_F32, STEP_SPARSE, REFRESH_OCCUPANCY, DILATED];

const LIBRARY: [(&str, &str); 7] = [
    ("math", include_str!("../../../shaders/lib/math.wgsl")),
    ("paged", include_str!("../../../shaders/lib/paged.wgsl")),
    ("values", include_str!("../../../shaders/lib/values.wgsl")),
    ("grid", include_str!("../../../shaders/lib/grid.wgsl")),
    ("march", include_str!("../../../shaders/lib/march.wgsl")),
    ("reduce", include_str!("../../../shaders/lib/reduce.wgsl")),
    ("occupancy", include_str!("../../../shaders/lib/occupancy.wgsl")),
];

/// `AtomicF32` and, per named buffer B, `B_add(i, x)` and `B_set(i, x)`.
fn atomics_prelude(native: bool, buffers: &[&str]) -> String {
    let mut s = String::new();
    if native {
        s.push_str("alias AtomicF32 = atomic<f32>;\n");
        for b in buffers {
            s.push_str(&format!(
                "fn {b}_add(i: u32, x: f32) {{ atomicAdd(&{b}[i], x); }}\n\
                 fn {b}_set(i: u32, x: f32) {{ atomicStore(&{b}[i], x); }}\n"
            ));
        }
    } else {
        s.push_str("alias AtomicF32 = atomic<u32>;\n");
        for b in buffers {
            s.push_str(&format!(
                "fn {b}_add(i: u32, x: f32) {{\n\
                 \x20   var old = atomicLoad(&{b}[i]);\n\
                 \x20   loop {{\n\
                 \x20       let r = atomicCompareExchangeWeak(&{b}[i], old, bitcast<u32>(bitcast<f32>(old) + x));\n\
                 \x20       if r.exchanged {{ break; }}\n\
                 \x20       old = r.old_value;\n\
                 \x20   }}\n\
                 }}\n\
                 fn {b}_set(i: u32, x: f32) {{ atomicStore(&{b}[i], bitcast<u32>(x)); }}\n"
            ));
        }
    }
    s
}

/// The complete WGSL of a kernel: its includes, then its own text.
pub fn assemble(kernel: &Kernel, native_atomics: bool) -> Result<String, GpuError> {
    let mut out = String::new();
    for line in kernel.source.lines() {
        let Some(rest) = line.trim().strip_prefix("// #include ") else {
            continue;
        };
        let mut words = rest.split_whitespace();
        match words.next() {
            Some("atomics") => {
                let buffers: Vec<&str> = words.collect();
                out.push_str(&atomics_prelude(native_atomics, &buffers));
            }
            Some(name) => {
                let (_, text) = LIBRARY.iter().find(|(n, _)| *n == name).ok_or_else(|| GpuError::Shader {
                    kernel: kernel.name.into(),
                    reason: format!("unknown include {name:?}"),
                })?;
                out.push_str(text);
            }
            None => {}
        }
        out.push('\n');
    }
    out.push_str(kernel.source);
    Ok(out)
}

/// Parse and validate an assembled kernel with naga, the compiler wgpu itself runs.
pub fn validate(kernel: &Kernel, native_atomics: bool) -> Result<(), GpuError> {
    let src = assemble(kernel, native_atomics)?;
    let fail = |reason: String| GpuError::Shader { kernel: kernel.name.into(), reason };
    let module = naga::front::wgsl::parse_str(&src).map_err(|e| fail(e.emit_to_string(&src)))?;
    let caps = if native_atomics {
        naga::valid::Capabilities::default() | naga::valid::Capabilities::SHADER_FLOAT32_ATOMIC
    } else {
        naga::valid::Capabilities::default()
    };
    naga::valid::Validator::new(naga::valid::ValidationFlags::all(), caps)
        .validate(&module)
        .map_err(|e| fail(e.emit_to_string(&src)))?;
    if !module.entry_points.iter().any(|ep| ep.name == kernel.name) {
        return Err(fail(format!("no entry point named {:?} (kernels are named after their CPU twin)", kernel.name)));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shader_passes_naga_in_both_atomic_forms() {
        for k in &KERNELS {
            for native in [true, false] {
                if let Err(e) = validate(k, native) {
                    panic!("{} (native float atomics: {native}):\n{e}", k.name);
                }
            }
        }
    }

    #[test]
    fn every_file_in_shaders_is_a_known_kernel() {
        // A new kernel file that is not listed in KERNELS would never be validated or built.
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders");
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .filter(|n| n.ends_with(".wgsl"))
            .collect();
        names.sort();
        let mut known: Vec<String> = KERNELS.iter().map(|k| format!("{}.wgsl", k.name)).collect();
        known.sort();
        assert_eq!(names, known);
    }

    #[test]
    fn every_library_file_is_included_by_a_kernel() {
        // Naga sees a library file only inside a kernel that includes it.
        let dir = concat!(env!("CARGO_MANIFEST_DIR"), "/shaders/lib");
        let mut names: Vec<String> = std::fs::read_dir(dir)
            .unwrap()
            .filter_map(|e| e.ok())
            .filter_map(|e| e.file_name().to_string_lossy().strip_suffix(".wgsl").map(String::from))
            .collect();
        names.sort();
        let mut known: Vec<String> = LIBRARY.iter().map(|(n, _)| n.to_string()).collect();
        known.sort();
        assert_eq!(names, known);
        for (name, _) in &LIBRARY {
            let line = format!("// #include {name}");
            assert!(
                KERNELS.iter().any(|k| k.source.lines().any(|l| l.trim() == line)),
                "no kernel includes lib/{name}.wgsl"
            );
        }
    }

    #[test]
    fn a_broken_shader_is_reported_with_its_name() {
        let bad = Kernel { name: "ray", source: "// #include math\nfn ray() { let x: f32 = 1u; }" };
        let err = validate(&bad, true).unwrap_err().to_string();
        assert!(err.starts_with("shader ray:"), "{err}");
    }
}
