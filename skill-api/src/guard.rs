//! Panic containment: every call into a skill runs under `catch_unwind`.
//!
//! A plugin carries its own copy of `std`, so a panic that escaped an `extern "C"` function
//! would abort the host. [`Guarded`] implements the boundary trait [`Skill`] for any
//! [`SkillLogic`], turning panics into [`SkillError::Panicked`] with message and location.

use std::cell::RefCell;
use std::panic::{self, AssertUnwindSafe};
use std::sync::Once;

use abi_stable::sabi_trait::TD_Opaque;
use abi_stable::std_types::{RResult, RString};

use crate::view::{CellGeometry, CellView, Corner, ExpertStep, ObjectSpec, SceneSpec};
use crate::{ContextBytes, Skill, Skill_TO, SkillBox, SkillDescriptor, SkillError, SkillLogic};

thread_local! {
    static LAST_PANIC: RefCell<Option<String>> = const { RefCell::new(None) };
}

static QUIET_HOOK: Once = Once::new();

/// Replace this library's panic hook by one that records the panic instead of printing it:
/// the host prints one line for the error it gets back.
fn install_quiet_hook() {
    QUIET_HOOK.call_once(|| {
        panic::set_hook(Box::new(|info| {
            let msg = if let Some(s) = info.payload().downcast_ref::<&str>() {
                (*s).to_string()
            } else if let Some(s) = info.payload().downcast_ref::<String>() {
                s.clone()
            } else {
                "non-string panic payload".to_string()
            };
            let at = info
                .location()
                .map(|l| format!(" at {}:{}", l.file(), l.line()))
                .unwrap_or_default();
            LAST_PANIC.with(|p| *p.borrow_mut() = Some(format!("{msg}{at}")));
        }));
    });
}

/// Run `f`, turning a panic into [`SkillError::Panicked`].
pub fn guard_call<T>(f: impl FnOnce() -> T) -> RResult<T, SkillError> {
    install_quiet_hook();
    match panic::catch_unwind(AssertUnwindSafe(f)) {
        Ok(v) => RResult::ROk(v),
        Err(_) => {
            let msg = LAST_PANIC
                .with(|p| p.borrow_mut().take())
                .unwrap_or_else(|| "unknown panic".to_string());
            RResult::RErr(SkillError::Panicked(RString::from(msg)))
        }
    }
}

/// Adapts a [`SkillLogic`] to the boundary trait [`Skill`].
pub struct Guarded<T>(T);

impl<T: SkillLogic> Guarded<T> {
    /// Box a skill as the trait object the root module hands out.
    pub fn boxed(logic: T) -> SkillBox {
        Skill_TO::from_value(Guarded(logic), TD_Opaque)
    }
}

impl<T: SkillLogic> Skill for Guarded<T> {
    fn descriptor(&self) -> RResult<SkillDescriptor, SkillError> {
        guard_call(|| SkillDescriptor::from(self.0.descriptor()))
    }

    fn sample_scene(
        &self,
        seed: u64,
        object: &ObjectSpec,
        cell: &CellGeometry,
        goal: Corner,
    ) -> RResult<SceneSpec, SkillError> {
        match guard_call(|| self.0.sample_scene(seed, object, cell, goal)) {
            RResult::ROk(Ok(scene)) => RResult::ROk(scene),
            RResult::ROk(Err(msg)) => RResult::RErr(SkillError::Invalid(msg.into())),
            RResult::RErr(e) => RResult::RErr(e),
        }
    }

    fn reset(&mut self, view: &CellView) -> RResult<(), SkillError> {
        guard_call(|| self.0.reset(view))
    }

    fn act(&mut self, view: &CellView) -> RResult<ExpertStep, SkillError> {
        guard_call(|| self.0.act(view))
    }

    fn success(&self, view: &CellView) -> RResult<bool, SkillError> {
        guard_call(|| self.0.success(view))
    }

    fn segment_success(&self, view: &CellView, segment: u32) -> RResult<bool, SkillError> {
        guard_call(|| self.0.segment_success(view, segment))
    }

    fn set_context(&mut self, context: ContextBytes) -> RResult<(), SkillError> {
        // SAFETY: the host passes the bytes of a live `Context` for the call's duration.
        let context = unsafe { context.read() };
        guard_call(|| self.0.set_context(&context))
    }
}
