//! The weights wire format: a versioned little-endian binary body holding
//! exactly what a renderer needs to apply a model (feature spec with its
//! normalisation, and per material its label, name, colour and classifier),
//! and nothing it does not (training hyperparameters, provenance). An 11-8-1
//! MLP with one material is about 500 bytes; the model file's JSON is ~5 KB.
//!
//! ```text
//! offset size
//!  0     4    magic "VPWT"
//!  4     2    version (u16, WIRE_VERSION)
//!  6     2    flags (u16, must be 0)
//!  8     8    created_unix_s (u64, the model file's provenance)
//! 16          feature spec:
//!        1      inputs: bit 0 value, 1 gradient, 2 neighbours,
//!                       3 position (grid), 4 position (world mm)
//!        1      channels (1 or 3)
//!        8·c    per channel: offset f32, scale f32
//!        4      gradient_scale f32
//!        12     world_offset_mm 3 × f32
//!        4      world_scale_per_mm f32
//!        1    material count (≥ 1)
//!             per material:
//!        1      paint label
//!        12     colour 3 × f32 (linear RGB)
//!        1+n    name: length u8, UTF-8 bytes
//!        4+4+4  samples_in u32, samples_out u32, training_seconds f32
//!        1      classifier kind: 1 MLP, 2 SVM
//!               MLP: n_inputs u16, hidden u16, then hidden·n_inputs + 2·hidden + 1
//!                    f32 (w1 | b1 | w2 | b2, the GPU's layout)
//!               SVM: length u32, then the classifier's compact JSON (SVMs are
//!                    large either way; only the PRE path renders them)
//! ```
//! The body must end exactly after the last material. Decoding checks every
//! length against the bytes left before allocating, so a hostile length
//! cannot exhaust memory, and then runs the model file's own validation.

use thiserror::Error;

use crate::classify::mlp::{Mlp, MlpParams};
use crate::classify::model::{validate_materials, AnyClassifier, MaterialModel};
use crate::features::{ChannelNorm, FeatureSpec, Inputs, PositionMode};

pub const MAGIC: [u8; 4] = *b"VPWT";
pub const WIRE_VERSION: u16 = 1;

const KIND_MLP: u8 = 1;
const KIND_SVM: u8 = 2;

const INPUT_VALUE: u8 = 1 << 0;
const INPUT_GRADIENT: u8 = 1 << 1;
const INPUT_NEIGHBOURS: u8 = 1 << 2;
const INPUT_POSITION_GRID: u8 = 1 << 3;
const INPUT_POSITION_MM: u8 = 1 << 4;

#[derive(Debug, Error)]
pub enum WireError {
    #[error("not volpaint weights (the body does not start with \"VPWT\")")]
    BadMagic,
    #[error("weights format version {0} is newer than this volpaint understands ({WIRE_VERSION})")]
    Version(u16),
    #[error("body ends after {at} bytes, {need} more needed for {what}")]
    Truncated {
        what: &'static str,
        at: usize,
        need: usize,
    },
    #[error("{0} bytes after the last material")]
    Trailing(usize),
    #[error("{0}")]
    Invalid(String),
}

/// What a weights body carries: enough to classify and render, no training
/// state.
#[derive(Debug, Clone)]
pub struct WireModel {
    pub created_unix_s: u64,
    pub features: FeatureSpec,
    pub materials: Vec<MaterialModel>,
}

/// Encodes a (validated) model's spec and materials. Names longer than 255
/// bytes are cut at a character boundary (they are display names).
pub fn encode(created_unix_s: u64, features: &FeatureSpec, materials: &[MaterialModel]) -> Vec<u8> {
    let mut out = Vec::with_capacity(512);
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&WIRE_VERSION.to_le_bytes());
    out.extend_from_slice(&0u16.to_le_bytes());
    out.extend_from_slice(&created_unix_s.to_le_bytes());

    let i = features.inputs;
    let bits = (i.value as u8 * INPUT_VALUE)
        | (i.gradient as u8 * INPUT_GRADIENT)
        | (i.neighbors as u8 * INPUT_NEIGHBOURS)
        | match i.position {
            None => 0,
            Some(PositionMode::Grid) => INPUT_POSITION_GRID,
            Some(PositionMode::WorldMm) => INPUT_POSITION_MM,
        };
    out.push(bits);
    // A validated spec has 1 or 3 channels.
    out.push(features.channels as u8);
    for n in &features.norm {
        put_f32s(&mut out, &[n.offset, n.scale]);
    }
    put_f32s(&mut out, &[features.gradient_scale]);
    put_f32s(&mut out, &features.world_offset_mm);
    put_f32s(&mut out, &[features.world_scale_per_mm]);

    // Labels are distinct u8 values >= 2, so at most 254 materials.
    out.push(materials.len().min(u8::MAX as usize) as u8);
    for m in materials.iter().take(u8::MAX as usize) {
        out.push(m.label);
        put_f32s(&mut out, &m.colour);
        let mut end = m.name.len().min(u8::MAX as usize);
        while !m.name.is_char_boundary(end) {
            end -= 1;
        }
        out.push(end as u8);
        out.extend_from_slice(&m.name.as_bytes()[..end]);
        out.extend_from_slice(&saturating_u32(m.samples_in).to_le_bytes());
        out.extend_from_slice(&saturating_u32(m.samples_out).to_le_bytes());
        put_f32s(&mut out, &[m.training_seconds as f32]);
        match &m.classifier {
            AnyClassifier::Mlp(mlp) => {
                out.push(KIND_MLP);
                // MAX_INPUTS and MAX_HIDDEN (4096) fit in u16.
                out.extend_from_slice(&(mlp.n_inputs() as u16).to_le_bytes());
                out.extend_from_slice(&(mlp.hidden() as u16).to_le_bytes());
                put_f32s(&mut out, mlp.parameters());
            }
            AnyClassifier::Svm(svm) => {
                out.push(KIND_SVM);
                let json = serde_json::to_vec(svm).expect("an SVM serialises to JSON");
                out.extend_from_slice(&saturating_u32(json.len()).to_le_bytes());
                out.extend_from_slice(&json);
            }
        }
    }
    out
}

/// Decodes and validates a weights body.
pub fn decode(body: &[u8]) -> Result<WireModel, WireError> {
    let mut r = Reader { body, at: 0 };
    if r.take(4, "the magic")? != MAGIC {
        return Err(WireError::BadMagic);
    }
    let version = r.u16("the version")?;
    if version > WIRE_VERSION {
        return Err(WireError::Version(version));
    }
    if version == 0 {
        return Err(WireError::Invalid("weights format version 0".into()));
    }
    let flags = r.u16("the flags")?;
    if flags != 0 {
        return Err(WireError::Invalid(format!(
            "unknown flags {flags:#06x} (version {version} defines none)"
        )));
    }
    let created_unix_s = u64::from_le_bytes(r.array("the creation time")?);

    let bits = r.u8("the input set")?;
    if bits & !0x1f != 0 || bits & (INPUT_POSITION_GRID | INPUT_POSITION_MM) == 0x18 {
        return Err(WireError::Invalid(format!("input set {bits:#04x}")));
    }
    let inputs = Inputs {
        value: bits & INPUT_VALUE != 0,
        gradient: bits & INPUT_GRADIENT != 0,
        neighbors: bits & INPUT_NEIGHBOURS != 0,
        position: if bits & INPUT_POSITION_GRID != 0 {
            Some(PositionMode::Grid)
        } else if bits & INPUT_POSITION_MM != 0 {
            Some(PositionMode::WorldMm)
        } else {
            None
        },
    };
    let channels = r.u8("the channel count")? as usize;
    if channels != 1 && channels != 3 {
        return Err(WireError::Invalid(format!(
            "{channels} channels (expected 1 or 3)"
        )));
    }
    let mut norm = Vec::with_capacity(channels);
    for _ in 0..channels {
        let [offset, scale] = r.f32s::<2>("a channel normalisation")?;
        norm.push(ChannelNorm { offset, scale });
    }
    let [gradient_scale] = r.f32s::<1>("the gradient scale")?;
    let world_offset_mm = r.f32s::<3>("the world offset")?;
    let [world_scale_per_mm] = r.f32s::<1>("the world scale")?;
    let features = FeatureSpec {
        inputs,
        channels,
        norm,
        gradient_scale,
        world_offset_mm,
        world_scale_per_mm,
        bank: None,
        // Weights other than 1 come only with a bank, which the server
        // refuses (server::load_servable).
        position_weight: 1.0,
    };
    features
        .validate()
        .map_err(|e| WireError::Invalid(e.to_string()))?;

    let count = r.u8("the material count")?;
    let mut materials = Vec::with_capacity(count as usize);
    for _ in 0..count {
        let label = r.u8("a material label")?;
        let colour = r.f32s::<3>("a material colour")?;
        let name_len = r.u8("a material name")? as usize;
        let name = std::str::from_utf8(r.take(name_len, "a material name")?)
            .map_err(|_| WireError::Invalid(format!("material {label}: name is not UTF-8")))?
            .to_string();
        if !colour.iter().all(|c| c.is_finite()) {
            return Err(WireError::Invalid(format!(
                "material '{name}': colour {colour:?} is not finite"
            )));
        }
        let samples_in = r.u32("the sample counts")? as usize;
        let samples_out = r.u32("the sample counts")? as usize;
        let [training_seconds] = r.f32s::<1>("the training time")?;
        let classifier = match r.u8("the classifier kind")? {
            KIND_MLP => {
                let n_inputs = r.u16("the MLP size")? as usize;
                let hidden = r.u16("the MLP size")? as usize;
                let n = hidden * n_inputs + 2 * hidden + 1;
                let theta = r.f32_vec(n, "the MLP weights")?;
                let (w1, rest) = theta.split_at(hidden * n_inputs);
                let (b1, rest) = rest.split_at(hidden);
                let (w2, b2) = rest.split_at(hidden);
                let mlp = Mlp::from_weights(n_inputs, w1, b1, w2, b2[0], MlpParams::default())
                    .map_err(|e| WireError::Invalid(format!("material '{name}': {e}")))?;
                AnyClassifier::Mlp(mlp)
            }
            KIND_SVM => {
                let len = r.u32("the SVM length")? as usize;
                let json = r.take(len, "the SVM")?;
                let svm = serde_json::from_slice(json)
                    .map_err(|e| WireError::Invalid(format!("material '{name}': SVM: {e}")))?;
                AnyClassifier::Svm(svm)
            }
            other => {
                return Err(WireError::Invalid(format!(
                    "material '{name}': unknown classifier kind {other}"
                )))
            }
        };
        materials.push(MaterialModel {
            name,
            label,
            colour,
            classifier,
            samples_in,
            samples_out,
            training_seconds: f64::from(training_seconds),
        });
    }
    if r.at != body.len() {
        return Err(WireError::Trailing(body.len() - r.at));
    }
    validate_materials(&features, &materials).map_err(|e| WireError::Invalid(e.to_string()))?;
    Ok(WireModel {
        created_unix_s,
        features,
        materials,
    })
}

/// The entity tag of a body: a quoted 64-bit FNV-1a hash of its bytes, so
/// the same weights written again keep their tag (and pollers get 304).
pub fn etag(body: &[u8]) -> String {
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    let hash = body
        .iter()
        .fold(OFFSET, |h, &b| (h ^ u64::from(b)).wrapping_mul(PRIME));
    format!("\"{hash:016x}\"")
}

fn put_f32s(out: &mut Vec<u8>, values: &[f32]) {
    for v in values {
        out.extend_from_slice(&v.to_le_bytes());
    }
}

fn saturating_u32(v: usize) -> u32 {
    u32::try_from(v).unwrap_or(u32::MAX)
}

struct Reader<'a> {
    body: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], WireError> {
        let left = self.body.len() - self.at;
        if n > left {
            return Err(WireError::Truncated {
                what,
                at: self.body.len(),
                need: n - left,
            });
        }
        let s = &self.body[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn array<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N], WireError> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8, WireError> {
        Ok(self.take(1, what)?[0])
    }
    fn u16(&mut self, what: &'static str) -> Result<u16, WireError> {
        Ok(u16::from_le_bytes(self.array(what)?))
    }
    fn u32(&mut self, what: &'static str) -> Result<u32, WireError> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }
    fn f32s<const N: usize>(&mut self, what: &'static str) -> Result<[f32; N], WireError> {
        let mut out = [0.0; N];
        for v in &mut out {
            *v = f32::from_le_bytes(self.array(what)?);
        }
        Ok(out)
    }
    /// `n` f32s; the length is checked against the bytes left before any
    /// allocation.
    fn f32_vec(&mut self, n: usize, what: &'static str) -> Result<Vec<f32>, WireError> {
        let bytes = self.take(n.saturating_mul(4), what)?;
        Ok(bytes
            .chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::classify::mlp::MlpParams;

    fn spec() -> FeatureSpec {
        FeatureSpec {
            inputs: Inputs::all(1),
            channels: 1,
            norm: vec![ChannelNorm {
                offset: 3.0,
                scale: 0.01,
            }],
            gradient_scale: 1.0,
            world_offset_mm: [1.0, 2.0, 3.0],
            world_scale_per_mm: 0.004,
            bank: None,
            position_weight: 1.0,
        }
    }

    fn material(label: u8, seed: u64) -> MaterialModel {
        let params = MlpParams {
            seed,
            ..MlpParams::default()
        };
        MaterialModel {
            name: "brain".into(),
            label,
            colour: [1.0, 0.4, 0.7],
            classifier: AnyClassifier::Mlp(Mlp::new(11, params).expect("mlp")),
            samples_in: 10,
            samples_out: 20,
            training_seconds: 0.5,
        }
    }

    #[test]
    fn round_trip_keeps_weights_bit_exact() {
        let mats = vec![material(2, 1), material(3, 2)];
        let body = encode(42, &spec(), &mats);
        let back = decode(&body).expect("decode");
        assert_eq!(back.created_unix_s, 42);
        assert_eq!(back.features, spec());
        assert_eq!(back.materials.len(), 2);
        for (a, b) in mats.iter().zip(&back.materials) {
            let (AnyClassifier::Mlp(a_mlp), AnyClassifier::Mlp(b_mlp)) =
                (&a.classifier, &b.classifier)
            else {
                panic!("kind changed");
            };
            assert_eq!(a_mlp.parameters(), b_mlp.parameters());
            assert_eq!((a.label, &a.name, a.colour), (b.label, &b.name, b.colour));
        }
    }

    #[test]
    fn one_11_8_1_material_is_about_half_a_kilobyte() {
        let body = encode(0, &spec(), &[material(2, 1)]);
        // 105 weights (420 bytes) + 46 bytes of spec/header + 36 of material.
        assert_eq!(body.len(), 16 + 30 + 1 + 1 + 12 + 6 + 12 + 1 + 4 + 420);
    }

    #[test]
    fn every_truncation_and_corruption_is_an_error() {
        let body = encode(0, &spec(), &[material(2, 1)]);
        for n in 0..body.len() {
            assert!(decode(&body[..n]).is_err(), "prefix of {n} bytes accepted");
        }
        let mut long = body.clone();
        long.push(0);
        assert!(matches!(decode(&long), Err(WireError::Trailing(1))));
        let mut newer = body.clone();
        newer[4] = 9;
        assert!(matches!(decode(&newer), Err(WireError::Version(9))));
        // A NaN weight (last 4 bytes are b2).
        let mut nan = body.clone();
        let at = nan.len() - 4;
        nan[at..].copy_from_slice(&f32::NAN.to_le_bytes());
        assert!(matches!(decode(&nan), Err(WireError::Invalid(_))));
        // A huge declared hidden size must fail on length, not allocate.
        let mut huge = body;
        let hidden_at = 16 + 30 + 1 + 1 + 12 + 6 + 12 + 1 + 2;
        huge[hidden_at..hidden_at + 2].copy_from_slice(&u16::MAX.to_le_bytes());
        assert!(matches!(decode(&huge), Err(WireError::Truncated { .. })));
    }

    #[test]
    fn etag_depends_on_content_only() {
        let a = encode(0, &spec(), &[material(2, 1)]);
        let b = encode(0, &spec(), &[material(2, 2)]);
        assert_eq!(etag(&a), etag(&a.clone()));
        assert_ne!(etag(&a), etag(&b));
        assert_eq!(etag(&a).len(), 18);
    }
}
