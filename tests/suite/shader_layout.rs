//! The Rust mirrors of the GLSL blocks have the GLSL layout: the test reads each block (and
//! the structs it uses) from `glsl/`, computes its std430 layout, and compares the size and
//! every member's offset and size with the `#[repr(C)]` struct. It also checks that every
//! specialization-constant ID and workgroup size in `glsl/` is one of the names generated from
//! `src/gpu/shader_ids.rs`, never a bare number.
//! Guards: `features::gpu`, `features::flow::gpu`, `gmm::gpu`, `render::gpu`, `render::camera`, `tf::shader`,
//! `gpu::shader_ids`, `tools/build.rs`.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use voxmix::features::flow::gpu::FlowPush;
use voxmix::features::gpu::FeaturesPush;
use voxmix::gmm::gpu::{ComponentGpu, EstepPush, GroupGpu};
use voxmix::render::camera::CameraGpu;
use voxmix::render::gpu::{BricksPush, FrameGpu};
use voxmix::tf::EtfGpu;

fn glsl_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("glsl")
}

fn read(rel: &str) -> String {
    let p = glsl_dir().join(rel);
    std::fs::read_to_string(&p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

/// The text without `//` comments.
fn strip_comments(s: &str) -> String {
    s.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The member declarations between the braces that follow `header` in `src`.
fn block_members(src: &str, header: &str) -> Vec<(String, String)> {
    let src = strip_comments(src);
    let at = src
        .find(header)
        .unwrap_or_else(|| panic!("`{header}` not found"));
    let open = at + src[at..].find('{').expect("block opens");
    let close = open + src[open..].find('}').expect("block closes");
    let mut out = Vec::new();
    for decl in src[open + 1..close].split(';') {
        let decl = decl.trim();
        if decl.is_empty() {
            continue;
        }
        let (ty, names) = decl.split_once(char::is_whitespace).expect("type and name");
        for name in names.split(',') {
            out.push((ty.trim().to_string(), name.trim().to_string()));
        }
    }
    out
}

/// std430 (alignment, size) of a GLSL type; `structs` holds the structs seen so far.
fn std430(ty: &str, structs: &HashMap<String, (usize, usize)>) -> (usize, usize) {
    match ty {
        "float" | "uint" | "int" | "bool" => (4, 4),
        "vec2" | "uvec2" | "ivec2" => (8, 8),
        "vec3" | "uvec3" | "ivec3" => (16, 12),
        "vec4" | "uvec4" | "ivec4" => (16, 16),
        other => *structs
            .get(other)
            .unwrap_or_else(|| panic!("unknown GLSL type `{other}`")),
    }
}

/// Offsets and sizes of the members of a std430 block, and its (alignment, size).
fn layout(
    members: &[(String, String)],
    structs: &HashMap<String, (usize, usize)>,
) -> (Vec<(String, usize, usize)>, usize, usize) {
    let mut offset = 0usize;
    let mut align_max = 1usize;
    let mut out = Vec::new();
    for (ty, name) in members {
        let (a, mut size) = std430(ty, structs);
        let mut name = name.clone();
        if let Some((base, rest)) = name.clone().split_once('[') {
            // Arrays: stride = size rounded up to the alignment (std430).
            let n: usize = rest.trim_end_matches(']').parse().unwrap_or(0);
            size = size.div_ceil(a) * a * n;
            name = base.to_string();
        }
        offset = offset.div_ceil(a) * a;
        out.push((name, offset, size));
        offset += size;
        align_max = align_max.max(a);
    }
    (out, align_max, offset.div_ceil(align_max) * align_max)
}

fn glsl_struct(
    src: &str,
    name: &str,
    structs: &mut HashMap<String, (usize, usize)>,
) -> Vec<(String, usize, usize)> {
    let (members, align, size) = layout(&block_members(src, &format!("struct {name}")), structs);
    structs.insert(name.to_string(), (align, size));
    members
}

/// (name, offset, size) of each field of a Rust struct, in declaration order.
macro_rules! rust_layout {
    ($t:ty, $($f:ident),+ $(,)?) => {{
        let z: $t = bytemuck::Zeroable::zeroed();
        vec![$((stringify!($f), std::mem::offset_of!($t, $f), std::mem::size_of_val(&z.$f))),+]
    }};
}

fn compare(
    what: &str,
    glsl: &[(String, usize, usize)],
    glsl_size: usize,
    rust: &[(&str, usize, usize)],
    rust_size: usize,
) {
    assert_eq!(
        glsl.len(),
        rust.len(),
        "{what}: GLSL members {glsl:?} vs Rust fields {rust:?}"
    );
    for (g, r) in glsl.iter().zip(rust) {
        assert_eq!(
            (g.1, g.2),
            (r.1, r.2),
            "{what}: GLSL `{}` at {} ({} bytes) vs Rust `{}` at {} ({} bytes)",
            g.0,
            g.1,
            g.2,
            r.0,
            r.1,
            r.2
        );
    }
    assert_eq!(glsl_size, rust_size, "{what}: size");
}

#[test]
fn camera_and_etf_structs_match_their_mirrors() {
    let mut structs = HashMap::new();
    let cam = glsl_struct(&read("common/camera.glsl"), "Camera", &mut structs);
    compare(
        "Camera",
        &cam,
        structs["Camera"].1,
        &rust_layout!(
            CameraGpu,
            position,
            projection,
            forward,
            tan_half_angle,
            right,
            parallel_scale,
            up,
            aspect,
            image_size,
            pad
        ),
        std::mem::size_of::<CameraGpu>(),
    );
    let etf = glsl_struct(&read("common/etf.glsl"), "Etf", &mut structs);
    compare(
        "Etf",
        &etf,
        structs["Etf"].1,
        &rust_layout!(
            EtfGpu, mean, whiten_xx, whiten_yx, whiten_yy, opacity, cull_q, pad1, color, pad2
        ),
        std::mem::size_of::<EtfGpu>(),
    );
    // Arrays of them: the Rust array stride is the std430 stride.
    assert_eq!(std::mem::align_of::<EtfGpu>(), structs["Etf"].0);
}

#[test]
fn push_constant_blocks_match_their_mirrors() {
    let structs = HashMap::new();
    let (m, _, size) = layout(
        &block_members(&read("features/features.comp"), "uniform Push"),
        &structs,
    );
    compare(
        "features Push",
        &m,
        size,
        &rust_layout!(
            FeaturesPush,
            nx,
            ny,
            nz,
            z_begin,
            z_count,
            buf_z0,
            inv_hx,
            inv_hy,
            inv_hz,
            g_scale,
            bins_x,
            bins_y
        ),
        std::mem::size_of::<FeaturesPush>(),
    );
    let (m, _, size) = layout(
        &block_members(&read("features/flow.comp"), "uniform Push"),
        &structs,
    );
    compare(
        "flow Push",
        &m,
        size,
        &rust_layout!(FlowPush, nx, ny, nz, z_begin, z_count, buf_z0, inv_hx, inv_hy, inv_hz),
        std::mem::size_of::<FlowPush>(),
    );
    let (m, _, size) = layout(
        &block_members(&read("gmm/estep.comp"), "uniform Push"),
        &structs,
    );
    compare(
        "estep Push",
        &m,
        size,
        &rust_layout!(EstepPush, count, out_base),
        std::mem::size_of::<EstepPush>(),
    );
    let (m, _, size) = layout(
        &block_members(&read("render/bricks.comp"), "uniform Push"),
        &structs,
    );
    compare(
        "bricks Push",
        &m,
        size,
        &rust_layout!(BricksPush, grid, dims),
        std::mem::size_of::<BricksPush>(),
    );
}

#[test]
fn raycast_frame_block_matches_its_mirror() {
    let mut structs = HashMap::new();
    glsl_struct(&read("common/camera.glsl"), "Camera", &mut structs);
    let (m, _, size) = layout(
        &block_members(&read("render/raycast.comp"), "buffer FrameBlock"),
        &structs,
    );
    compare(
        "raycast FrameBlock",
        &m,
        size,
        &rust_layout!(
            FrameGpu,
            camera,
            box_extent,
            background,
            march,
            grid,
            dims,
            image_origin,
            image_extent,
            vis_grid
        ),
        std::mem::size_of::<FrameGpu>(),
    );
}

/// The E-step reads components and groups as pairs of `vec4` (`params[2j]`, `params[2j + 1]`;
/// likewise `groups`): each record is two vec4 and its fields sit at the lanes the shader
/// reads: c = .x, shift = .yz of the first; a = .xyz of the second (groups: mean = .xy,
/// weight = .z; cov = .xyz).
#[test]
fn estep_records_are_pairs_of_vec4() {
    let structs = HashMap::new();
    let src = read("gmm/estep.comp");
    for (header, name) in [("buffer Params", "params[]"), ("buffer Groups", "groups[]")] {
        let m = block_members(&src, header);
        assert_eq!(m, vec![("vec4".to_string(), name.to_string())]);
        assert_eq!(std430("vec4", &structs), (16, 16));
    }
    assert!(
        src.contains("params[2u * j]") || src.contains("params[2u*j]"),
        "first vec4 of component j"
    );
    compare(
        "estep component",
        &[
            ("c".into(), 0, 4),
            ("shift".into(), 4, 8),
            ("r11".into(), 12, 4),
            ("white".into(), 16, 12),
            ("pad".into(), 28, 4),
        ],
        32,
        &rust_layout!(ComponentGpu, c, shift, r11, white, pad1),
        std::mem::size_of::<ComponentGpu>(),
    );
    compare(
        "estep group",
        &[
            ("mean".into(), 0, 8),
            ("weight".into(), 8, 4),
            ("pad".into(), 12, 4),
            ("cov".into(), 16, 12),
            ("pad".into(), 28, 4),
        ],
        32,
        &rust_layout!(GroupGpu, mean, weight, pad0, cov, pad1),
        std::mem::size_of::<GroupGpu>(),
    );
}

fn all_glsl(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).expect("glsl/").flatten() {
        let p = e.path();
        if p.is_dir() {
            all_glsl(&p, out);
        } else {
            out.push(p);
        }
    }
}

/// Specialization-constant IDs and workgroup sizes are written once, in
/// `src/gpu/shader_ids.rs`: the GLSL uses the generated `VX_*` names only.
#[test]
fn shader_ids_are_named_not_numbered() {
    let ids = std::fs::read_to_string(
        Path::new(env!("CARGO_MANIFEST_DIR")).join("src/gpu/shader_ids.rs"),
    )
    .expect("shader_ids.rs");
    let names: Vec<String> = ids
        .lines()
        .filter_map(|l| l.trim().strip_prefix("pub const "))
        .map(|r| format!("VX_{}", r.split(':').next().unwrap_or("").trim()))
        .collect();
    assert!(names.len() > 20, "{names:?}");
    let mut files = Vec::new();
    all_glsl(&glsl_dir(), &mut files);
    let mut used = String::new();
    for f in files {
        let text = strip_comments(&std::fs::read_to_string(&f).expect("read"));
        for key in [
            "constant_id",
            "local_size_x",
            "local_size_y",
            "local_size_z",
        ] {
            let mut rest = text.as_str();
            while let Some(i) = rest.find(key) {
                rest = &rest[i + key.len()..];
                let value: String = rest
                    .trim_start_matches("_id")
                    .trim_start()
                    .trim_start_matches('=')
                    .trim_start()
                    .chars()
                    .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                    .collect();
                assert!(
                    names.contains(&value),
                    "{}: `{key}` is `{value}`, not a name from src/gpu/shader_ids.rs",
                    f.display()
                );
            }
        }
        used.push_str(&text);
    }
    // Every ID of a specialization constant is used by some shader.
    for n in names.iter().filter(|n| n.contains("_SPEC_")) {
        assert!(used.contains(n.as_str()), "{n} is used by no shader");
    }
}
