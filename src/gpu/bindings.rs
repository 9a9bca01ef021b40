// Descriptor binding numbers of set 0, one name each, shared by Rust and
// GLSL: build.rs includes this file and defines every entry of `BINDINGS`
// as a macro `BINDING_<name>` for each shader, so
// `layout(binding = BINDING_RAY_PARAMS)` in GLSL and the binding lists
// built in Rust use one number. (Plain comments: build.rs
// includes the file with `include!`, where inner doc comments are refused.)
//
// PRE and POST share a layout's first two bindings; past them a number
// means one thing in each mode, named for it.

/// Every shader's volume (sampler3D).
pub const VOLUME: u32 = 0;
/// The ray caster's RenderParams uniform block (raycast.vert and every
/// ray-casting fragment shader).
pub const RAY_PARAMS: u32 = 1;
/// The compute classifier's certainty output (image3D).
pub const CLASSIFY_OUTPUT: u32 = 1;
/// FeatureParams (shaders/lib/features.glsl): classify and POST.
pub const FEATURE_PARAMS: u32 = 2;
/// MLP weights (uniform or storage) or the SVM's block: classify and POST.
pub const MODEL: u32 = 3;
/// The SVM's running sums between uniform chunks (classify).
pub const CLASSIFY_SVM_PARTIAL: u32 = 4;
/// The first of the feature bank's images in the classify shaders.
pub const CLASSIFY_BANK_0: u32 = 5;
/// PRE: the first of the per-material certainty images (one per material,
/// `MAX_MATERIALS` of them).
pub const RAY_PRE_CERTAINTY_0: u32 = 2;
/// The occupancy grid: PRE's per-brick maxima, POST's per-brick upper bounds.
pub const RAY_OCCUPANCY: u32 = 6;
/// PRE: the shading texture (normal and material 0's certainty).
pub const RAY_PRE_NORMALS: u32 = 7;
/// POST: per-brick lower bounds (full bricks).
pub const RAY_POST_LOWER_BOUNDS: u32 = 4;
/// POST: the normals texture (full bricks shaded from it).
pub const RAY_POST_NORMALS: u32 = 5;
/// POST: the packed neighbourhood image (usampler3D).
pub const RAY_POST_NEIGHBOURHOOD: u32 = 7;
/// POST of a bank model: the first of the bank's images.
pub const RAY_POST_BANK_0: u32 = 8;

/// Name and number of each; the shaders see `BINDING_<name>`.
pub const BINDINGS: [(&str, u32); 14] = [
    ("VOLUME", VOLUME),
    ("RAY_PARAMS", RAY_PARAMS),
    ("CLASSIFY_OUTPUT", CLASSIFY_OUTPUT),
    ("FEATURE_PARAMS", FEATURE_PARAMS),
    ("MODEL", MODEL),
    ("CLASSIFY_SVM_PARTIAL", CLASSIFY_SVM_PARTIAL),
    ("CLASSIFY_BANK_0", CLASSIFY_BANK_0),
    ("RAY_PRE_CERTAINTY_0", RAY_PRE_CERTAINTY_0),
    ("RAY_OCCUPANCY", RAY_OCCUPANCY),
    ("RAY_PRE_NORMALS", RAY_PRE_NORMALS),
    ("RAY_POST_LOWER_BOUNDS", RAY_POST_LOWER_BOUNDS),
    ("RAY_POST_NORMALS", RAY_POST_NORMALS),
    ("RAY_POST_NEIGHBOURHOOD", RAY_POST_NEIGHBOURHOOD),
    ("RAY_POST_BANK_0", RAY_POST_BANK_0),
];
