//! Rust mirrors of GLSL interface blocks (push constants, uniform and storage
//! blocks). Pattern for every block:
//! - `#[repr(C)]` + `bytemuck::Pod`, fields in GLSL order with explicit
//!   padding fields where std140/std430 would insert it (never rely on
//!   implicit padding: Pod forbids it, which is the point);
//! - compile-time size/offset asserts next to the struct;
//! - a doc comment naming the shader and block;
//! - an entry in the reflection test below, which reads the offsets from the
//!   compiled SPIR-V, so a changed shader cannot silently disagree.
//!
//! GLSL layout reminders: `vec3`/`ivec3` align to 16 bytes but occupy 12, so
//! a scalar may follow in the same 16 bytes (as in [`CopyParams`]); arrays in
//! std140 (uniform blocks) have a 16-byte stride, in std430 (push constants,
//! storage blocks) their natural stride.

use std::mem::{offset_of, size_of};

use bytemuck::{Pod, Zeroable};

/// `layout(push_constant) uniform CopyParams` in shaders/copy_test.comp.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, Pod, Zeroable)]
pub struct CopyParams {
    /// `ivec3 dims`: volume size in voxels.
    pub dims: [i32; 3],
    /// `float scale`.
    pub scale: f32,
    /// `int channel`: texel component to read, 0..=3.
    pub channel: i32,
}

const _: () = assert!(size_of::<CopyParams>() == 20);
const _: () = assert!(offset_of!(CopyParams, dims) == 0);
const _: () = assert!(offset_of!(CopyParams, scale) == 12);
const _: () = assert!(offset_of!(CopyParams, channel) == 16);

#[cfg(test)]
mod tests {
    use super::*;
    use crate::gpu::shaders;
    use rspirv::dr::{Instruction, Module, Operand};
    use rspirv::spirv::{Decoration, Op, StorageClass};

    /// Offsets and byte size of the struct behind the module's push-constant
    /// variable, from its OpMemberDecorate Offset decorations and member types.
    fn push_constant_layout(words: &[u32]) -> (Vec<u32>, u32) {
        let module: Module = rspirv::dr::load_words(words).expect("valid SPIR-V");
        let find = |id: u32| -> &Instruction {
            module
                .types_global_values
                .iter()
                .find(|i| i.result_id == Some(id))
                .unwrap_or_else(|| panic!("no definition for %{id}"))
        };
        let var = module
            .types_global_values
            .iter()
            .find(|i| {
                i.class.opcode == Op::Variable
                    && i.operands.first()
                        == Some(&Operand::StorageClass(StorageClass::PushConstant))
            })
            .expect("shader has a push-constant block");
        let pointer = find(var.result_type.expect("variable has a type"));
        let struct_id = pointer.operands[1].unwrap_id_ref();
        let members = find(struct_id).operands.len();
        let mut offsets = vec![u32::MAX; members];
        for a in &module.annotations {
            if a.class.opcode == Op::MemberDecorate
                && a.operands[0].unwrap_id_ref() == struct_id
                && a.operands[2] == Operand::Decoration(Decoration::Offset)
            {
                offsets[a.operands[1].unwrap_literal_bit32() as usize] =
                    a.operands[3].unwrap_literal_bit32();
            }
        }
        // Size = end of the last member (std430 push constants: no tail padding
        // that a Rust mirror would need).
        let last_type = find(struct_id).operands[members - 1].unwrap_id_ref();
        let size = offsets[members - 1] + type_size(&find, last_type);
        (offsets, size)
    }

    fn type_size<'m>(find: &impl Fn(u32) -> &'m Instruction, id: u32) -> u32 {
        let ty = find(id);
        match ty.class.opcode {
            Op::TypeInt | Op::TypeFloat => ty.operands[0].unwrap_literal_bit32() / 8,
            Op::TypeVector => {
                type_size(find, ty.operands[0].unwrap_id_ref())
                    * ty.operands[1].unwrap_literal_bit32()
            }
            other => panic!("type_size: extend for {other:?}"),
        }
    }

    #[test]
    fn copy_params_matches_spirv() {
        let (offsets, size) = push_constant_layout(shaders::COPY_TEST.words());
        assert_eq!(
            offsets,
            vec![
                offset_of!(CopyParams, dims) as u32,
                offset_of!(CopyParams, scale) as u32,
                offset_of!(CopyParams, channel) as u32,
            ]
        );
        assert_eq!(size as usize, size_of::<CopyParams>());
    }

    #[test]
    fn every_shader_is_valid_spirv() {
        for shader in shaders::ALL {
            let words = shader.words();
            assert_eq!(words.first(), Some(&0x0723_0203), "{} magic", shader.name);
            rspirv::dr::load_words(words).unwrap_or_else(|e| panic!("{}: {e}", shader.name));
        }
    }
}
