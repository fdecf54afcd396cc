//! Decoding untrusted bytes with third-party decoders that may panic.
//!
//! The `parquet` and `arrow` crates panic on some malformed files instead of returning
//! an error (found by `tests/integration/fuzz.rs`: an out-of-bounds index in the RLE decoder,
//! `unimplemented!` for unknown type ids in the embedded Arrow schema, among others).
//! A user's file must give a located error (exit 2), never a crash, so every reader of
//! a user's Parquet file runs its decoding inside [`catch_decoder_panic`].
//!
//! The panic hook still runs on a panic; a message from it ("thread panicked at
//! parquet/src/...") would precede the clean error, so the first call installs a hook
//! that stays silent on a thread while it is inside this function and defers to the
//! previous hook everywhere else. This needs unwinding (the workspace never sets
//! `panic = "abort"`).
use std::cell::Cell;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::Once;

thread_local! {
    /// How deep this thread is inside [`catch_decoder_panic`].
    static GUARDED: Cell<u32> = const { Cell::new(0) };
}
static QUIET_HOOK: Once = Once::new();

/// Run `f`; a panic inside it becomes `Err(its message)`. `f` must not leave shared
/// state half-updated (it decodes into values it owns), hence `AssertUnwindSafe`.
pub fn catch_decoder_panic<T>(f: impl FnOnce() -> T) -> Result<T, String> {
    QUIET_HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if GUARDED.with(Cell::get) == 0 {
                previous(info);
            }
        }));
    });
    GUARDED.with(|g| g.set(g.get() + 1));
    let r = catch_unwind(AssertUnwindSafe(f));
    GUARDED.with(|g| g.set(g.get() - 1));
    r.map_err(|p| {
        p.downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "a panic without a message".into())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_panic_becomes_its_message_and_values_pass_through() {
        assert_eq!(catch_decoder_panic(|| 3), Ok(3));
        let e = catch_decoder_panic(|| -> u8 { panic!("bad page {}", 7) });
        assert_eq!(e, Err("bad page 7".to_string()));
        let v: Vec<u8> = Vec::new();
        #[allow(clippy::unnecessary_operation)]
        let e = catch_decoder_panic(|| v[1]);
        assert!(e.unwrap_err().contains("index out of bounds"));
        // Outside the guard the depth is back to 0 (the normal hook runs again).
        assert_eq!(GUARDED.with(Cell::get), 0);
    }
}
