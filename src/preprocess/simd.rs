//! Runtime instruction-set dispatch for the preprocessing hot loops.
//!
//! The crate is built for baseline x86-64 (SSE2, 4 f32 lanes) so one binary runs on every
//! observatory machine. The filters and the non-local means loop are plain safe Rust written so the
//! compiler vectorises them; `simd_dispatch!` compiles such a function body three times — for
//! AVX-512F (16 lanes), AVX2 (8 lanes) and the baseline — and picks one per call with
//! `is_x86_feature_detected!` (a cached atomic load). The body is the same source in all three,
//! so the results are identical up to the order of f32 operations the compiler keeps (it does not
//! reassociate floating point, so in practice they are bit-identical). Measured on the 2-core
//! development machine: AVX2 about 3× the SSE2 build for the NLM band loop, 1.5–2× for the
//! min/max networks. This module has no code of its own beyond the macro.

/// Define `fn NAME(args) -> RET { body }` compiled for AVX-512F, AVX2 and baseline x86-64, the
/// widest the CPU has chosen at each call. Arguments must be plain (non-generic) types; call the
/// function at a coarse grain (a band of rows), since the choice costs a load and a branch.
macro_rules! simd_dispatch {
    ($(#[$meta:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$meta])*
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            fn portable($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx512f")]
                unsafe fn avx512($($arg: $ty),*) $(-> $ret)? {
                    portable($($arg),*)
                }
                #[target_feature(enable = "avx2")]
                unsafe fn avx2($($arg: $ty),*) $(-> $ret)? {
                    portable($($arg),*)
                }
                if std::arch::is_x86_feature_detected!("avx512f") {
                    // SAFETY: the CPU has AVX-512F (checked on the line above); the body is safe
                    // Rust compiled with that instruction set enabled.
                    return unsafe { avx512($($arg),*) };
                }
                if std::arch::is_x86_feature_detected!("avx2") {
                    // SAFETY: as above, for AVX2.
                    return unsafe { avx2($($arg),*) };
                }
            }
            portable($($arg),*)
        }
    };
}

pub(crate) use simd_dispatch;
