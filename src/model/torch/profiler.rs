//! libtorch's CPU profiler (src/model/profiler.cpp): [`profile`] runs a closure under it
//! and returns the operators that ran ([`OpTime`]).

use crate::model::ModelError;

extern "C" {
    /// src/model/profiler.cpp: libtorch's CPU profiler.
    fn graspd_profile_start() -> i32;
    fn graspd_profile_stop(buf: *mut std::ffi::c_char, cap: usize) -> usize;
}

/// One operator in a libtorch profile: how often it ran and its summed inclusive time (an op's
/// time includes the ops it calls, so `aten::linear` holds its `aten::addmm`).
#[derive(Debug, Clone, PartialEq)]
pub struct OpTime {
    pub name: String,
    pub calls: u64,
    pub total: std::time::Duration,
}

/// Runs `f` under libtorch's CPU profiler (what torch.profiler uses in Python) and returns its
/// result with the operators that ran, by name. One profile at a time per process; the
/// profiler's own cost (a few microseconds per op) is in the times.
pub fn profile<T>(f: impl FnOnce() -> T) -> Result<(T, Vec<OpTime>), ModelError> {
    // SAFETY: no arguments; the function catches every C++ exception.
    if unsafe { graspd_profile_start() } != 0 {
        return Err(ModelError::Torch("libtorch's profiler did not start (is another profile running?)".into()));
    }
    let out = f();
    let mut buf = vec![0u8; 1 << 20];
    // SAFETY: buf holds cap bytes; the function writes at most cap, NUL included.
    let need = unsafe { graspd_profile_stop(buf.as_mut_ptr().cast(), buf.len()) };
    if need >= buf.len() {
        return Err(ModelError::Torch(format!("profile of {need} bytes does not fit its buffer")));
    }
    let text = String::from_utf8_lossy(&buf[..need]);
    if let Some(reason) = text.strip_prefix('!') {
        return Err(ModelError::Torch(format!("libtorch's profiler: {reason}")));
    }
    let ops = text
        .lines()
        .filter_map(|line| {
            let mut f = line.rsplitn(3, '\t');
            let ns: u64 = f.next()?.parse().ok()?;
            let calls: u64 = f.next()?.parse().ok()?;
            Some(OpTime { name: f.next()?.to_string(), calls, total: std::time::Duration::from_nanos(ns) })
        })
        .collect();
    Ok((out, ops))
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind, Tensor};

    /// The profiler sees the ops that ran, with their call counts, and nothing from before it.
    #[test]
    fn profile_counts_the_ops_that_ran() {
        let a = Tensor::randn([64, 64], (Kind::Float, Device::Cpu));
        let _ = a.matmul(&a); // before: not in the profile
        let (sum, ops) = profile(|| {
            let mut acc = a.shallow_clone();
            for _ in 0..3 {
                acc = acc.matmul(&a).tanh();
            }
            f64::try_from(acc.sum(Kind::Double)).unwrap()
        })
        .unwrap();
        assert!(sum.is_finite());
        let calls = |name: &str| ops.iter().find(|o| o.name == name).map(|o| o.calls);
        assert_eq!(calls("aten::matmul"), Some(3), "{ops:?}");
        assert_eq!(calls("aten::tanh"), Some(3), "{ops:?}");
        assert!(ops.iter().all(|o| o.calls > 0), "{ops:?}");
        assert!(ops.iter().any(|o| o.name == "aten::matmul" && o.total > std::time::Duration::ZERO), "{ops:?}");
    }
}
