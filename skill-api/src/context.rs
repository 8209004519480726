//! How the contract grows without refusing the plugins built before (since 1.1).
//!
//! [`CellView`](crate::CellView) and the other `#[repr(C)]` types of 1.0 are frozen: a new
//! field would change their layout, and abi_stable refuses a plugin whose layouts differ.
//! What a skill may learn beyond them arrives in [`Context`], a plain struct that only ever
//! grows at its end and crosses the boundary as bytes and a length ([`ContextBytes`]),
//! through a trait method that a 1.0 plugin does not have: its vtable is shorter, abi_stable
//! accepts the shorter prefix, and the host's call falls back to the method's default.
//!
//! - A plugin built against an older contract reads the fields it knows; the host always
//!   sends them all.
//! - A field the host did not send (a plugin newer than the host cannot load: the host
//!   refuses a newer minor) would read as its default; [`Context::sent`] says which arrived.
//! - Adding a field: append it below the last one, bump skill-api's minor version, and have
//!   the host fill it in. Never reorder, resize or remove one.

use abi_stable::StableAbi;

/// What the host tells a skill about its episode beyond the views (skill-api 1.1+).
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Context {
    /// Mass of the episode's object, kilograms (1.1).
    pub object_mass: f32,
    /// Friction coefficient of the episode's object (1.1).
    pub object_friction: f32,
    // New fields go here, at the end only.
}

impl Default for Context {
    fn default() -> Self {
        Context {
            object_mass: f32::NAN,
            object_friction: f32::NAN,
        }
    }
}

impl Context {
    /// The bytes of this context as they cross the boundary.
    ///
    /// # Safety
    ///
    /// The result points into `self`: it must not be used (passed to a skill's
    /// `set_context`, or read) once `self` is gone. A safe function cannot promise that for
    /// a `Copy` value without a lifetime, which is why making one is `unsafe`.
    pub unsafe fn as_bytes(&self) -> ContextBytes {
        ContextBytes {
            ptr: (self as *const Context).cast::<u8>(),
            len: std::mem::size_of::<Context>() as u32,
        }
    }

    /// How many bytes of it the host sent (a context from an older host is shorter).
    pub fn sent(bytes: &ContextBytes) -> usize {
        (bytes.len as usize).min(std::mem::size_of::<Context>())
    }
}

/// A [`Context`] as it crosses the boundary: a pointer to the host's struct and its size
/// in bytes. The layout of this type never changes, whatever `Context` grows to. Valid only
/// during the call it is passed to.
///
/// Its fields are private and every way to make one is `unsafe` ([`Context::as_bytes`],
/// [`ContextBytes::from_raw_parts`]): a skill's `set_context` is a safe method that reads
/// through the pointer, so safe code must not be able to hand it a dangling or short one.
/// (Visibility is not part of abi_stable's layout: plugins built when the fields were public
/// load as before.)
///
/// ```compile_fail
/// // Safe code cannot make one from an arbitrary pointer.
/// let bytes = skill_api::ContextBytes { ptr: std::ptr::null(), len: 8 };
/// ```
#[repr(C)]
#[derive(StableAbi, Clone, Copy, Debug)]
pub struct ContextBytes {
    ptr: *const u8,
    len: u32,
}

impl ContextBytes {
    /// The bytes at `ptr`, `len` of them.
    ///
    /// # Safety
    ///
    /// `ptr` must point to `len` readable bytes (the start of a [`Context`], or of the
    /// shorter one an older host sends) for as long as the result is used.
    pub unsafe fn from_raw_parts(ptr: *const u8, len: u32) -> ContextBytes {
        ContextBytes { ptr, len }
    }

    /// How many bytes the host sent.
    pub fn len(&self) -> u32 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Copy the context out: the fields the host sent, defaults for the rest.
    ///
    /// # Safety
    ///
    /// `ptr` must point to `len` readable bytes, as the host guarantees during the call.
    pub unsafe fn read(&self) -> Context {
        let mut ctx = Context::default();
        let n = Context::sent(self);
        if !self.ptr.is_null() && n > 0 {
            // SAFETY: the host's bytes are readable for `len >= n`; the destination is a
            // `Context` of at least `n` bytes, and `Context` is plain `f32`s (any bits valid).
            unsafe {
                std::ptr::copy_nonoverlapping(self.ptr, (&mut ctx as *mut Context).cast::<u8>(), n);
            }
        }
        ctx
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_context_reads_back_and_a_short_one_keeps_defaults() {
        let c = Context {
            object_mass: 0.25,
            object_friction: 0.8,
        };
        // SAFETY: `c` outlives every use of `bytes`.
        let bytes = unsafe { c.as_bytes() };
        assert_eq!(unsafe { bytes.read() }, c);
        // An older host that sent only the mass.
        // SAFETY: the first 4 of `c`'s bytes, which outlive `short`.
        let short = unsafe { ContextBytes::from_raw_parts(bytes.ptr, 4) };
        let back = unsafe { short.read() };
        assert_eq!(back.object_mass, 0.25);
        assert!(back.object_friction.is_nan());
    }
}
