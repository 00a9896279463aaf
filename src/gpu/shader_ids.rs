// The constants the Rust side and the GLSL side share: specialization-constant IDs, the
// values of enumerating specialization constants, and workgroup sizes. This file is the
// single source: `tools/build.rs` reads it and writes every `pub const NAME: u32 = V;` as
// `#define VX_NAME V` into the generated header `shader_ids.glsl`, which the shaders
// include; the Rust code uses the constants directly. Keep to that one-line form.

// glsl/features/features.comp
/// Workgroup width of the feature kernel (also the size of its shared max array).
pub const FEATURES_LOCAL: u32 = 64;
/// Specialization constant: workgroup width (`local_size_x_id`).
pub const FEATURES_SPEC_LOCAL: u32 = 0;
/// Specialization constant: `MODE`, one of `FEATURES_MODE_*`.
pub const FEATURES_SPEC_MODE: u32 = 1;
/// Specialization constant: `WRITE_PACKED` (unorm16x2 slab for the sampled image).
pub const FEATURES_SPEC_WRITE_PACKED: u32 = 2;
/// Specialization constant: `WRITE_HISTOGRAM`.
pub const FEATURES_SPEC_WRITE_HISTOGRAM: u32 = 3;
/// Specialization constant: `WRITE_VALID` (the packed image gets a validity channel:
/// unorm16x4 texels (value', gradient', valid, 0), all 0 for missing voxels).
pub const FEATURES_SPEC_WRITE_VALID: u32 = 4;
/// `MODE`: per-workgroup max |∇value'|.
pub const FEATURES_MODE_GRADIENT_MAX: u32 = 0;
/// `MODE`: features, packed slab and histogram.
pub const FEATURES_MODE_CLASSIFY: u32 = 1;

// glsl/features/flow.comp
/// Workgroup width of the flow-quantity kernel.
pub const FLOW_LOCAL: u32 = 64;
/// Specialization constant: workgroup width (`local_size_x_id`).
pub const FLOW_SPEC_LOCAL: u32 = 0;
/// Specialization constant: `QUANTITY`, one of `FLOW_QUANTITY_*`.
pub const FLOW_SPEC_QUANTITY: u32 = 1;
/// `QUANTITY`: |u|.
pub const FLOW_QUANTITY_MAGNITUDE: u32 = 0;
/// `QUANTITY`: |∇ × u|.
pub const FLOW_QUANTITY_VORTICITY: u32 = 1;
/// `QUANTITY`: the Q-criterion.
pub const FLOW_QUANTITY_Q: u32 = 2;
/// `QUANTITY`: λ2.
pub const FLOW_QUANTITY_LAMBDA2: u32 = 3;

// glsl/gmm/estep.comp
/// Workgroup width of the EM pass.
pub const ESTEP_LOCAL: u32 = 64;
/// Specialization constant: workgroup width (`local_size_x_id`).
pub const ESTEP_SPEC_LOCAL: u32 = 0;
/// Specialization constant: `K`, the number of components.
pub const ESTEP_SPEC_K: u32 = 1;
/// Specialization constant: `NSUB`, the most subgroups of one workgroup.
pub const ESTEP_SPEC_NSUB: u32 = 2;
/// Specialization constant: `INPUT`, one of `ESTEP_INPUT_*`.
pub const ESTEP_SPEC_INPUT: u32 = 3;
/// `INPUT`: tightly packed vec2 points.
pub const ESTEP_INPUT_POINTS: u32 = 0;
/// `INPUT`: weighted groups with a within-group covariance.
pub const ESTEP_INPUT_GROUPS: u32 = 1;

// glsl/render/bricks.comp
/// Workgroup width of the brick-bounds pass (one brick per invocation).
pub const BRICKS_LOCAL: u32 = 64;

// glsl/render/raycast.comp
/// Ray-cast workgroup width in pixels. llvmpipe runs 8 invocations per SIMD vector in
/// local-index order, so 8×8 puts a row of 8 pixels in one vector.
pub const RAYCAST_WORKGROUP_X: u32 = 8;
/// Ray-cast workgroup height in pixels.
pub const RAYCAST_WORKGROUP_Y: u32 = 8;
/// Specialization constant: `NUM_ETF`, the visible ETFs.
pub const RAYCAST_SPEC_NUM_ETF: u32 = 0;
/// Specialization constant: `MODE`, one of `RAYCAST_MODE_*`.
pub const RAYCAST_SPEC_MODE: u32 = 1;
/// Specialization constant: `SHADING`.
pub const RAYCAST_SPEC_SHADING: u32 = 2;
/// Specialization constant: `SKIP` (empty-space skipping).
pub const RAYCAST_SPEC_SKIP: u32 = 3;
/// Specialization constant: `JITTER`.
pub const RAYCAST_SPEC_JITTER: u32 = 4;
/// Specialization constant: `CULL` (per-brick ETF masks).
pub const RAYCAST_SPEC_CULL: u32 = 5;
/// Specialization constant: `COUNTERS` (diagnostic counters instead of the colour).
pub const RAYCAST_SPEC_COUNTERS: u32 = 6;
/// Specialization constant: workgroup width (`local_size_x_id`).
pub const RAYCAST_SPEC_WORKGROUP_X: u32 = 7;
/// Specialization constant: `MASKED` (the feature image carries a validity channel).
pub const RAYCAST_SPEC_MASKED: u32 = 9;
/// Specialization constant: workgroup height (`local_size_y_id`).
pub const RAYCAST_SPEC_WORKGROUP_Y: u32 = 8;
/// Specialization constant: `VISIBILITY` (per-pixel, per-ETF shares of the opacity).
pub const RAYCAST_SPEC_VISIBILITY: u32 = 10;
/// Specialization constant: `FLAT` (constant-extinction bricks integrated as one chord).
pub const RAYCAST_SPEC_FLAT: u32 = 11;
/// Specialization constant: `BIN_VISIBILITY` (each segment's opacity added to the feature
/// bin of its mid features).
pub const RAYCAST_SPEC_BIN_VISIBILITY: u32 = 12;
/// `BIN_VISIBILITY`: fixed-point units per unit of opacity (2^24: a ray's opacity is at most
/// 1, so one run fits an int, and 2^40 pixels' opacity fits the 64-bit sums).
pub const RAYCAST_BIN_SCALE: u32 = 16777216;
/// The brick-mask bit of a constant-extinction brick (`FLAT` renders at most 31 ETFs, so no
/// ETF has this bit).
pub const RAYCAST_FLAT_BIT: u32 = 2147483648;
/// `MODE`: segments integrated analytically.
pub const RAYCAST_MODE_ANALYTIC: u32 = 0;
/// `MODE`: extinction at the segment start times its length.
pub const RAYCAST_MODE_NUMERIC: u32 = 1;
