//! libpocketsphinx (Debian's 5prealpha) loaded with dlopen: the few functions graspd
//! calls, loaded once per process with its logging off, and the lock every call holds.

use std::os::raw::{c_char, c_int, c_void};
use std::sync::{Mutex, MutexGuard, OnceLock};

use crate::command::CommandError;

#[repr(C)]
pub(super) struct PsDecoder {
    _p: [u8; 0],
}

#[repr(C)]
pub(super) struct CmdLn {
    _p: [u8; 0],
}

/// The few functions of libpocketsphinx 5prealpha (Debian's) that are used, with
/// the signatures of its pocketsphinx.h (not the older API the `pocketsphinx` crate binds).
pub(super) struct PsApi {
    _lib: libloading::Library,
    pub(super) ps_args: unsafe extern "C" fn() -> *const c_void,
    pub(super) cmd_ln_parse_r:
        unsafe extern "C" fn(*mut CmdLn, *const c_void, i32, *const *const c_char, i32) -> *mut CmdLn,
    pub(super) cmd_ln_free_r: unsafe extern "C" fn(*mut CmdLn) -> c_int,
    pub(super) ps_init: unsafe extern "C" fn(*mut CmdLn) -> *mut PsDecoder,
    pub(super) ps_free: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    pub(super) ps_set_jsgf_string: unsafe extern "C" fn(*mut PsDecoder, *const c_char, *const c_char) -> c_int,
    pub(super) ps_set_search: unsafe extern "C" fn(*mut PsDecoder, *const c_char) -> c_int,
    pub(super) ps_start_utt: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    pub(super) ps_process_raw: unsafe extern "C" fn(*mut PsDecoder, *const i16, usize, c_int, c_int) -> c_int,
    pub(super) ps_end_utt: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    pub(super) ps_get_hyp: unsafe extern "C" fn(*mut PsDecoder, *mut i32) -> *const c_char,
    pub(super) ps_get_n_frames: unsafe extern "C" fn(*mut PsDecoder) -> c_int,
    /// sphinxbase's; found through libpocketsphinx's dependency on libsphinxbase.so.3.
    err_set_logfp: unsafe extern "C" fn(*mut c_void),
}

/// sphinxbase keeps process-wide state that is not thread-safe. The worst of it is
/// the log `FILE*`: `ps_init` with `-logfn` fcloses the previous log file while
/// another decoder may be writing to it (a SIGSEGV when two engines were built and
/// used at once). So the library is loaded once per process and never unloaded
/// (unloading would also reset that state), logging is switched off right after
/// loading with `err_set_logfp(NULL)`, which only sets a flag, and every call into
/// the library holds this lock. One engine per daemon: never contended there.
static LIBRARY: Mutex<()> = Mutex::new(());

/// Holds [`LIBRARY`]; a panic while it was held leaves no broken state behind
/// (the library calls themselves do not unwind), so poisoning is ignored.
pub(super) fn library_lock() -> MutexGuard<'static, ()> {
    LIBRARY.lock().unwrap_or_else(|p| p.into_inner())
}

/// The library's soname in Debian 12.
pub const LIBPOCKETSPHINX: &str = "libpocketsphinx.so.3";

impl PsApi {
    /// The process's one loaded library. A failure is kept too: installing the
    /// library later needs a restart, which the error text implies.
    pub(super) fn get() -> Result<&'static PsApi, CommandError> {
        static API: OnceLock<Result<PsApi, String>> = OnceLock::new();
        API.get_or_init(|| {
            let api = PsApi::load().map_err(|e| e.to_string())?;
            // SAFETY: a NULL stream is err_set_logfp's "disable logging"; nothing
            // else runs in the library yet.
            unsafe { (api.err_set_logfp)(std::ptr::null_mut()) };
            Ok(api)
        })
        .as_ref()
        .map_err(|e| CommandError::Engine(e.clone()))
    }

    fn load() -> Result<PsApi, CommandError> {
        // SAFETY: loading a C library whose initialisers have no preconditions.
        let lib = unsafe { libloading::Library::new(LIBPOCKETSPHINX) }.map_err(|e| {
            CommandError::Engine(format!("{e} (install it with tests/command/setup-voice.sh, then restart graspd)"))
        })?;
        macro_rules! sym {
            ($name:ident) => {
                // SAFETY: the symbol has the declared signature in libpocketsphinx 5prealpha.
                *unsafe { lib.get(concat!(stringify!($name), "\0").as_bytes()) }
                    .map_err(|e| CommandError::Engine(format!("{LIBPOCKETSPHINX} lacks {}: {e}", stringify!($name))))?
            };
        }
        Ok(PsApi {
            ps_args: sym!(ps_args),
            cmd_ln_parse_r: sym!(cmd_ln_parse_r),
            cmd_ln_free_r: sym!(cmd_ln_free_r),
            ps_init: sym!(ps_init),
            ps_free: sym!(ps_free),
            ps_set_jsgf_string: sym!(ps_set_jsgf_string),
            ps_set_search: sym!(ps_set_search),
            ps_start_utt: sym!(ps_start_utt),
            ps_process_raw: sym!(ps_process_raw),
            ps_end_utt: sym!(ps_end_utt),
            ps_get_hyp: sym!(ps_get_hyp),
            ps_get_n_frames: sym!(ps_get_n_frames),
            err_set_logfp: sym!(err_set_logfp),
            _lib: lib,
        })
    }
}
