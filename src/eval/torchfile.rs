//! Reads a single tensor saved by Python's `torch.save` (the zip format of
//! PyTorch ≥ 1.6), without libtorch: Grasp-Anything ships its grasp labels as
//! such files, and `graspd eval` must read the downloaded dataset as it is.
//!
//! The file is an uncompressed zip holding `<name>/data.pkl` (a pickle that
//! calls `torch._utils._rebuild_tensor_v2` on a persistent storage id) and the
//! raw little-endian storages under `<name>/data/<key>`. This module implements
//! the zip directory, the pickle opcodes that pickle uses, and the rebuild.

use std::collections::HashMap;
use std::path::Path;
use std::rc::Rc;

/// Most elements one tensor may have (a Grasp-Anything label file holds a few hundred):
/// beyond, a size tuple is corrupt, and would be an allocation of its product.
pub const MAX_ELEMENTS: usize = 1 << 24;
/// Most tensors one pickle may rebuild (each rebuild reads its whole storage).
const MAX_REBUILDS: usize = 64;

#[derive(Debug, thiserror::Error)]
pub enum TorchFileError {
    #[error("{path}: {msg}")]
    Bad { path: String, msg: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        #[source]
        source: std::io::Error,
    },
}

/// A dense tensor as f64 values in row-major order.
#[derive(Debug, Clone, PartialEq)]
pub struct Tensor {
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Tensor {
    /// Rows of a 2-D tensor.
    pub fn rows(&self) -> impl Iterator<Item = &[f64]> {
        let cols = self.shape.get(1).copied().unwrap_or(1).max(1);
        self.data.chunks(cols)
    }
}

fn u16le(b: &[u8], at: usize) -> Option<usize> {
    Some(u16::from_le_bytes(b.get(at..at + 2)?.try_into().ok()?) as usize)
}
fn u32le(b: &[u8], at: usize) -> Option<usize> {
    Some(u32::from_le_bytes(b.get(at..at + 4)?.try_into().ok()?) as usize)
}

/// Entries of a zip file that stores them uncompressed, as `torch.save` does.
fn zip_entries(b: &[u8]) -> Result<HashMap<String, &[u8]>, String> {
    const EOCD: &[u8] = &[0x50, 0x4b, 0x05, 0x06];
    let eocd = (0..b.len().saturating_sub(21)).rev().find(|&i| &b[i..i + 4] == EOCD).ok_or("not a zip file")?;
    let count = u16le(b, eocd + 10).ok_or("truncated zip")?;
    let mut at = u32le(b, eocd + 16).ok_or("truncated zip")?;
    let mut out = HashMap::new();
    for _ in 0..count {
        if b.get(at..at + 4) != Some(&[0x50, 0x4b, 0x01, 0x02]) {
            return Err("bad zip central directory".into());
        }
        let method = u16le(b, at + 10).ok_or("truncated")?;
        let size = u32le(b, at + 20).ok_or("truncated")?;
        let (n, e, c) = (
            u16le(b, at + 28).ok_or("truncated")?,
            u16le(b, at + 30).ok_or("truncated")?,
            u16le(b, at + 32).ok_or("truncated")?,
        );
        let local = u32le(b, at + 42).ok_or("truncated")?;
        let name = String::from_utf8_lossy(b.get(at + 46..at + 46 + n).ok_or("truncated")?).to_string();
        if method != 0 {
            return Err(format!("zip entry {name} is compressed (method {method}); torch.save stores entries"));
        }
        let (ln, le) = (u16le(b, local + 26).ok_or("truncated")?, u16le(b, local + 28).ok_or("truncated")?);
        let start = local + 30 + ln + le;
        out.insert(name, b.get(start..start + size).ok_or("zip entry past end of file")?);
        at += 46 + n + e + c;
    }
    Ok(out)
}

/// A pickle value. Shared (`Rc`), so that memo references (`h`, `j`) copy a pointer: a
/// pickle that nests memoised tuples doubles their size per reference, and deep copies
/// would grow without bound.
#[derive(Debug, Clone)]
enum Val {
    None,
    Int(i64),
    Str(Rc<str>),
    Global(Rc<str>),
    Tuple(Rc<Vec<Val>>),
    Mark,
    /// A storage reference: (dtype name, key).
    Storage(Rc<str>, Rc<str>),
    Tensor(Rc<Tensor>),
    Other,
}

fn as_ints(v: &Val) -> Result<Vec<usize>, String> {
    match v {
        Val::Tuple(t) => t
            .iter()
            .map(|x| match x {
                Val::Int(i) if *i >= 0 => Ok(*i as usize),
                _ => Err("expected a tuple of non-negative ints".to_string()),
            })
            .collect(),
        _ => Err("expected a tuple".into()),
    }
}

fn storage_values(dtype: &str, raw: &[u8]) -> Result<Vec<f64>, String> {
    let conv = |w: usize, f: &dyn Fn(&[u8]) -> f64| raw.chunks_exact(w).map(f).collect::<Vec<f64>>();
    Ok(match dtype {
        "FloatStorage" => conv(4, &|c| f32::from_le_bytes(c.try_into().unwrap()) as f64),
        "DoubleStorage" => conv(8, &|c| f64::from_le_bytes(c.try_into().unwrap())),
        "LongStorage" => conv(8, &|c| i64::from_le_bytes(c.try_into().unwrap()) as f64),
        "IntStorage" => conv(4, &|c| i32::from_le_bytes(c.try_into().unwrap()) as f64),
        "ShortStorage" => conv(2, &|c| i16::from_le_bytes(c.try_into().unwrap()) as f64),
        "ByteStorage" | "BoolStorage" => raw.iter().map(|&x| x as f64).collect(),
        other => return Err(format!("unsupported storage type {other}")),
    })
}

/// Reads a storage (dtype name, key) of the archive as f64 values.
type StorageReader<'a> = dyn Fn(&str, &str) -> Result<Vec<f64>, String> + 'a;

/// `_rebuild_tensor_v2(storage, offset, size, stride, ...)`, gathering strided
/// elements into row-major order.
fn rebuild(args: &[Val], storages: &StorageReader) -> Result<Tensor, String> {
    let [Val::Storage(dtype, key), Val::Int(offset), size, stride, ..] = args else {
        return Err("unexpected _rebuild_tensor_v2 arguments".into());
    };
    let (shape, stride) = (as_ints(size)?, as_ints(stride)?);
    if shape.len() != stride.len() {
        return Err("size and stride differ in rank".into());
    }
    let offset = usize::try_from(*offset).map_err(|_| format!("storage offset {offset} is negative"))?;
    let numel = shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d)).filter(|&n| n <= MAX_ELEMENTS);
    let Some(numel) = numel else {
        return Err(format!("tensor size {shape:?} has more than {MAX_ELEMENTS} elements"));
    };
    let values = storages(dtype, key)?;
    // The farthest element the view reads, checked before any is: no stride can then overflow.
    if numel > 0 {
        let last = shape
            .iter()
            .zip(&stride)
            .try_fold(offset, |at, (&d, &s)| (d - 1).checked_mul(s).and_then(|x| at.checked_add(x)));
        if last.is_none_or(|l| l >= values.len()) {
            return Err("tensor view past the end of its storage".into());
        }
    }
    let mut data = Vec::with_capacity(numel);
    let mut idx = vec![0usize; shape.len()];
    for _ in 0..numel {
        let at = offset + idx.iter().zip(&stride).map(|(i, s)| i * s).sum::<usize>();
        data.push(*values.get(at).ok_or("tensor view past the end of its storage")?);
        for d in (0..shape.len()).rev() {
            idx[d] += 1;
            if idx[d] < shape[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    Ok(Tensor { shape, data })
}

/// Runs the pickle of a `torch.save`d tensor.
fn unpickle(p: &[u8], storages: &StorageReader) -> Result<Tensor, String> {
    let mut stack: Vec<Val> = Vec::new();
    let mut memo: HashMap<usize, Val> = HashMap::new();
    let mut rebuilds = 0usize;
    let mut i = 0usize;
    let take = |i: &mut usize, n: usize| -> Result<&[u8], String> {
        let s = p.get(*i..*i + n).ok_or("truncated pickle")?;
        *i += n;
        Ok(s)
    };
    let pop_mark = |stack: &mut Vec<Val>| -> Result<Vec<Val>, String> {
        let m = stack.iter().rposition(|v| matches!(v, Val::Mark)).ok_or("MARK missing")?;
        let items = stack.split_off(m + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let op = *p.get(i).ok_or("pickle ends without STOP")?;
        i += 1;
        match op {
            0x80 => i += 1,                // PROTO
            0x95 => i += 8,                // FRAME
            b'(' => stack.push(Val::Mark), // MARK
            b')' => stack.push(Val::Tuple(Rc::new(Vec::new()))),
            b'N' => stack.push(Val::None),
            0x88 | 0x89 => stack.push(Val::Other), // NEWTRUE / NEWFALSE (requires_grad)
            b'}' | b']' => stack.push(Val::Other), // EMPTY_DICT / EMPTY_LIST: contents unused here
            b'K' => stack.push(Val::Int(take(&mut i, 1)?[0] as i64)),
            b'M' => stack.push(Val::Int(u16::from_le_bytes(take(&mut i, 2)?.try_into().unwrap()) as i64)),
            b'J' => stack.push(Val::Int(i32::from_le_bytes(take(&mut i, 4)?.try_into().unwrap()) as i64)),
            0x8a => {
                // LONG1: little-endian two's complement
                let n = take(&mut i, 1)?[0] as usize;
                let b = take(&mut i, n)?;
                let mut v: i64 = 0;
                for (k, &x) in b.iter().enumerate().take(8) {
                    v |= (x as i64) << (8 * k);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n);
                }
                stack.push(Val::Int(v));
            }
            b'G' => {
                take(&mut i, 8)?; // BINFLOAT: no float argument matters here
                stack.push(Val::Other);
            }
            b'X' | 0x8c | b'U' | b'T' => {
                let n = match op {
                    b'X' | b'T' => u32::from_le_bytes(take(&mut i, 4)?.try_into().unwrap()) as usize,
                    _ => take(&mut i, 1)?[0] as usize,
                };
                stack.push(Val::Str(String::from_utf8_lossy(take(&mut i, n)?).into()));
            }
            b'c' => {
                let mut line = || -> Result<String, String> {
                    let end = p[i..].iter().position(|&c| c == b'\n').ok_or("bad GLOBAL")? + i;
                    let s = String::from_utf8_lossy(&p[i..end]).to_string();
                    i = end + 1;
                    Ok(s)
                };
                let (module, name) = (line()?, line()?);
                stack.push(Val::Global(format!("{module}.{name}").into()));
            }
            b'q' => {
                let k = take(&mut i, 1)?[0] as usize;
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            b'r' => {
                let k = u32::from_le_bytes(take(&mut i, 4)?.try_into().unwrap()) as usize;
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            0x94 => {
                let k = memo.len();
                memo.insert(k, stack.last().cloned().ok_or("empty stack")?);
            }
            b'h' => {
                let k = take(&mut i, 1)?[0] as usize;
                stack.push(memo.get(&k).cloned().ok_or("bad memo ref")?);
            }
            b'j' => {
                let k = u32::from_le_bytes(take(&mut i, 4)?.try_into().unwrap()) as usize;
                stack.push(memo.get(&k).cloned().ok_or("bad memo ref")?);
            }
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Val::Tuple(Rc::new(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize;
                if stack.len() < n {
                    return Err("stack underflow".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Val::Tuple(Rc::new(items)));
            }
            b'Q' => {
                // BINPERSID: ('storage', torch.<Type>Storage, key, location, numel)
                let pid = stack.pop().ok_or("empty stack")?;
                let Val::Tuple(t) = pid else { return Err("persistent id is not a tuple".into()) };
                match (t.first(), t.get(1), t.get(2)) {
                    (Some(Val::Str(s)), Some(Val::Global(g)), Some(Val::Str(key))) if &**s == "storage" => {
                        let dtype = g.rsplit('.').next().unwrap_or("").into();
                        stack.push(Val::Storage(dtype, key.clone()));
                    }
                    _ => return Err("unsupported persistent id".into()),
                }
            }
            b'R' => {
                let args = stack.pop().ok_or("empty stack")?;
                let func = stack.pop().ok_or("empty stack")?;
                let Val::Tuple(args) = args else { return Err("REDUCE args are not a tuple".into()) };
                match func {
                    Val::Global(g) if &*g == "torch._utils._rebuild_tensor_v2" => {
                        rebuilds += 1;
                        if rebuilds > MAX_REBUILDS {
                            return Err(format!("the pickle rebuilds more than {MAX_REBUILDS} tensors"));
                        }
                        stack.push(Val::Tensor(Rc::new(rebuild(&args, storages)?)))
                    }
                    _ => stack.push(Val::Other),
                }
            }
            b'e' => {
                pop_mark(&mut stack)?;
            } // APPENDS
            b'a' => {
                stack.pop();
            } // APPEND
            b'u' => {
                pop_mark(&mut stack)?;
            } // SETITEMS
            b's' => {
                stack.pop();
                stack.pop();
            } // SETITEM
            b'b' => {
                stack.pop();
            } // BUILD: state of an object we do not model
            b'.' => {
                return match stack.pop() {
                    Some(Val::Tensor(t)) => Ok(Rc::unwrap_or_clone(t)),
                    _ => Err("the pickle does not hold a single tensor".into()),
                };
            }
            other => return Err(format!("unsupported pickle opcode 0x{other:02x} at byte {}", i - 1)),
        }
    }
}

/// Loads the tensor of a `torch.save` file.
pub fn load(path: &Path) -> Result<Tensor, TorchFileError> {
    let p = path.display().to_string();
    let bytes = std::fs::read(path).map_err(|source| TorchFileError::Io { path: p.clone(), source })?;
    parse(&bytes, &p)
}

/// The tensor of a `torch.save` file's bytes; `name` names it in errors.
pub fn parse(bytes: &[u8], name: &str) -> Result<Tensor, TorchFileError> {
    let p = name.to_string();
    let bad = |msg: String| TorchFileError::Bad { path: p.clone(), msg };
    let entries = zip_entries(bytes).map_err(bad)?;
    let pkl_name = entries
        .keys()
        .find(|k| k.ends_with("/data.pkl"))
        .cloned()
        .ok_or_else(|| bad("no data.pkl in archive".into()))?;
    let prefix = pkl_name.trim_end_matches("data.pkl").to_string();
    let storages = |dtype: &str, key: &str| -> Result<Vec<f64>, String> {
        let raw = entries.get(&format!("{prefix}data/{key}")).ok_or(format!("storage {key} missing"))?;
        storage_values(dtype, raw)
    };
    unpickle(entries[&pkl_name], &storages).map_err(bad)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixture(name: &str) -> std::path::PathBuf {
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/eval").join(name)
    }

    const LABELS: [f64; 12] = [0.9, 10.0, 20.0, 30.0, 40.0, 45.5, 0.5, 1.0, 2.0, 3.0, 4.0, 5.0];

    #[test]
    fn reads_float_and_double_labels() {
        for f in ["labels_f32.pt", "labels_f64.pt"] {
            let t = load(&fixture(f)).unwrap();
            assert_eq!(t.shape, vec![2, 6]);
            for (a, b) in t.data.iter().zip(LABELS) {
                assert!((a - b).abs() < 1e-6, "{f}: {a} vs {b}");
            }
            assert_eq!(t.rows().count(), 2);
        }
    }

    #[test]
    fn follows_strides() {
        let t = load(&fixture("labels_transposed.pt")).unwrap();
        assert_eq!(t.shape, vec![6, 2]);
        assert!((t.data[0] - 0.9).abs() < 1e-6 && (t.data[1] - 0.5).abs() < 1e-6 && (t.data[2] - 10.0).abs() < 1e-6);
        let t = load(&fixture("labels_i64.pt")).unwrap();
        assert_eq!(t.data, vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0]);
    }

    #[test]
    fn refuses_garbage() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.pt");
        std::fs::write(&p, b"definitely not a zip").unwrap();
        assert!(load(&p).unwrap_err().to_string().contains("not a zip"));
        let mut bytes = std::fs::read(fixture("labels_f32.pt")).unwrap();
        bytes.truncate(bytes.len() / 2);
        std::fs::write(&p, &bytes).unwrap();
        assert!(load(&p).is_err());
    }

    fn binunicode(s: &str) -> Vec<u8> {
        let mut v = vec![b'X'];
        v.extend((s.len() as u32).to_le_bytes());
        v.extend(s.as_bytes());
        v
    }

    /// A pickle calling `_rebuild_tensor_v2` on a 16-float storage with this size tuple.
    fn rebuild_pickle(size: &[u32]) -> Vec<u8> {
        let mut p = b"ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
        p.push(b'(');
        p.extend(binunicode("storage"));
        p.extend(b"ctorch\nFloatStorage\n");
        p.extend(binunicode("0"));
        p.extend(binunicode("cpu"));
        p.extend([b'K', 16, b't', b'Q', b'K', 0]);
        // Row-major strides.
        let strides: Vec<u32> =
            (0..size.len()).map(|i| size[i + 1..].iter().fold(1u32, |a, &d| a.wrapping_mul(d))).collect();
        for dims in [size.to_vec(), strides] {
            p.push(b'(');
            for d in dims {
                p.push(b'J');
                p.extend(d.to_le_bytes());
            }
            p.push(b't');
        }
        p.extend(b"tR.");
        p
    }

    fn floats(_: &str, _: &str) -> Result<Vec<f64>, String> {
        Ok(vec![1.0; 16])
    }

    /// Found while fuzzing: a size tuple whose product overflows (a panic in debug, a
    /// capacity-overflow abort in release) or exceeds memory is refused before allocating.
    #[test]
    fn huge_sizes_are_refused_before_allocating() {
        assert_eq!(unpickle(&rebuild_pickle(&[4, 4]), &floats).unwrap().data.len(), 16);
        for size in [vec![0x7fff_ffff; 3], vec![1 << 30], vec![1 << 20, 1 << 20]] {
            let e = unpickle(&rebuild_pickle(&size), &floats).unwrap_err();
            assert!(e.contains("elements"), "{size:?}: {e}");
        }
        // Within the element bound but past the storage: refused before reading.
        let e = unpickle(&rebuild_pickle(&[4, 5]), &floats).unwrap_err();
        assert!(e.contains("past the end"), "{e}");
    }

    /// Memo references share their value: 64 doublings of a memoised tuple (2^64 leaves as
    /// copies) parse at once to "not a tensor".
    #[test]
    fn memo_references_do_not_copy_trees() {
        let mut p = vec![b'K', 1, b'q', 0];
        for _ in 0..64 {
            p.extend([b'h', 0, b'h', 0, 0x86, b'q', 0]);
        }
        p.push(b'.');
        let e = unpickle(&p, &floats).unwrap_err();
        assert!(e.contains("single tensor"), "{e}");
    }
}
