//! Reading original PyTorch checkpoints (`torch.save` zip archives, `.pth`) without Python.
//!
//! A `torch.save` file is a zip holding `<stem>/data.pkl` (a pickle whose tensors are
//! `torch._utils._rebuild_tensor_v2(storage, offset, size, stride, …)` calls, with the storages
//! as persistent ids) and the raw little-endian storages `<stem>/data/<key>`. libtorch's C++
//! loader does not accept these files, so this module implements the small subset of the pickle
//! machine that state dicts use.

use crate::{Error, Result};
use std::collections::HashMap;
use std::io::Read;
use std::path::Path;
use tch::{Kind, Tensor};

/// A decoded pickle value (only what state dicts contain).
#[derive(Debug, Clone)]
enum Value {
    None,
    Bool,
    Int(i64),
    Float,
    Str(String),
    Bytes,
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    Global(String, String),
    Storage {
        key: String,
        kind: Kind,
    },
    Tensor(Box<TensorRef>),
    /// Any other `callable(*args)`: parsed and ignored.
    Object,
}

#[derive(Debug, Clone)]
struct TensorRef {
    key: String,
    kind: Kind,
    offset: i64,
    size: Vec<i64>,
    stride: Vec<i64>,
}

fn bad(path: &str, msg: impl Into<String>) -> Error {
    Error::Weights {
        path: path.to_string(),
        problems: msg.into(),
    }
}

fn storage_kind(name: &str) -> Option<Kind> {
    Some(match name {
        "FloatStorage" => Kind::Float,
        "DoubleStorage" => Kind::Double,
        "HalfStorage" => Kind::Half,
        "BFloat16Storage" => Kind::BFloat16,
        "LongStorage" => Kind::Int64,
        "IntStorage" => Kind::Int,
        "ShortStorage" => Kind::Int16,
        "CharStorage" => Kind::Int8,
        "ByteStorage" => Kind::Uint8,
        "BoolStorage" => Kind::Bool,
        _ => return None,
    })
}

fn ints(v: &Value) -> Option<Vec<i64>> {
    match v {
        Value::Tuple(xs) | Value::List(xs) => xs
            .iter()
            .map(|x| match x {
                Value::Int(i) => Some(*i),
                _ => None,
            })
            .collect(),
        _ => None,
    }
}

struct Machine<'a> {
    data: &'a [u8],
    pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    label: &'a str,
}

impl<'a> Machine<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8]> {
        if self.pos + n > self.data.len() {
            return Err(bad(self.label, "truncated pickle"));
        }
        let s = &self.data[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8> {
        Ok(self.take(1)?[0])
    }
    fn u32(&mut self) -> Result<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn line(&mut self) -> Result<String> {
        let start = self.pos;
        while self.pos < self.data.len() && self.data[self.pos] != b'\n' {
            self.pos += 1;
        }
        let s = String::from_utf8_lossy(&self.data[start..self.pos]).into_owned();
        self.pos += 1;
        Ok(s)
    }
    fn pop(&mut self) -> Result<Value> {
        self.stack
            .pop()
            .ok_or_else(|| bad(self.label, "pickle stack underflow"))
    }
    fn pop_mark(&mut self) -> Result<Vec<Value>> {
        let m = self
            .marks
            .pop()
            .ok_or_else(|| bad(self.label, "pickle MARK missing"))?;
        if m > self.stack.len() {
            return Err(bad(self.label, "corrupt pickle (MARK)"));
        }
        Ok(self.stack.split_off(m))
    }
    fn str(&mut self, n: usize) -> Result<Value> {
        let b = self.take(n)?;
        Ok(Value::Str(String::from_utf8_lossy(b).into_owned()))
    }

    fn reduce(&self, f: Value, args: Vec<Value>) -> Value {
        if let Value::Global(m, n) = &f {
            match (m.as_str(), n.as_str()) {
                ("collections", "OrderedDict") => return Value::Dict(vec![]),
                ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                    if let (
                        Some(Value::Storage { key, kind }),
                        Some(Value::Int(off)),
                        Some(sz),
                        Some(st),
                    ) = (
                        args.first(),
                        args.get(1),
                        args.get(2).and_then(ints),
                        args.get(3).and_then(ints),
                    ) {
                        return Value::Tensor(Box::new(TensorRef {
                            key: key.clone(),
                            kind: *kind,
                            offset: *off,
                            size: sz,
                            stride: st,
                        }));
                    }
                }
                ("torch._utils", "_rebuild_parameter")
                | ("torch._utils", "_rebuild_parameter_with_state") => {
                    if let Some(t @ Value::Tensor(_)) = args.first() {
                        return t.clone();
                    }
                }
                _ => {}
            }
        }
        Value::Object
    }

    fn run(mut self) -> Result<Value> {
        loop {
            let op = self.u8()?;
            match op {
                0x80 => {
                    self.u8()?;
                } // PROTO
                0x95 => {
                    self.take(8)?;
                } // FRAME
                b'.' => return self.pop(),
                b'}' => self.stack.push(Value::Dict(vec![])),
                b']' => self.stack.push(Value::List(vec![])),
                b')' => self.stack.push(Value::Tuple(vec![])),
                b'N' => self.stack.push(Value::None),
                0x88 => self.stack.push(Value::Bool),
                0x89 => self.stack.push(Value::Bool),
                b'(' => self.marks.push(self.stack.len()),
                b'q' => {
                    let k = self.u8()? as u32;
                    let v = self.stack.last().cloned().unwrap_or(Value::None);
                    self.memo.insert(k, v);
                }
                b'r' => {
                    let k = self.u32()?;
                    let v = self.stack.last().cloned().unwrap_or(Value::None);
                    self.memo.insert(k, v);
                }
                0x94 => {
                    let k = self.memo.len() as u32;
                    let v = self.stack.last().cloned().unwrap_or(Value::None);
                    self.memo.insert(k, v);
                }
                b'h' | b'j' => {
                    let k = if op == b'h' {
                        self.u8()? as u32
                    } else {
                        self.u32()?
                    };
                    let v = self
                        .memo
                        .get(&k)
                        .cloned()
                        .ok_or_else(|| bad(self.label, format!("pickle memo {k} missing")))?;
                    self.stack.push(v);
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let v = self.str(n)?;
                    self.stack.push(v);
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let v = self.str(n)?;
                    self.stack.push(v);
                }
                b'B' | b'C' => {
                    let n = if op == b'B' {
                        self.u32()? as usize
                    } else {
                        self.u8()? as usize
                    };
                    self.take(n)?;
                    self.stack.push(Value::Bytes);
                }
                b'K' => {
                    let v = self.u8()? as i64;
                    self.stack.push(Value::Int(v));
                }
                b'M' => {
                    let b = self.take(2)?;
                    self.stack
                        .push(Value::Int(u16::from_le_bytes([b[0], b[1]]) as i64));
                }
                b'J' => {
                    let v = self.u32()? as i32 as i64;
                    self.stack.push(Value::Int(v));
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    let b = self.take(n)?;
                    let mut v: i64 = 0;
                    for (i, &x) in b.iter().enumerate().take(8) {
                        v |= (x as i64) << (8 * i);
                    }
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        v -= 1i64 << (8 * n);
                    }
                    self.stack.push(Value::Int(v));
                }
                b'G' => {
                    self.take(8)?;
                    self.stack.push(Value::Float);
                }
                b'c' => {
                    let m = self.line()?;
                    let n = self.line()?;
                    self.stack.push(Value::Global(m, n));
                }
                0x93 => {
                    let n = self.pop()?;
                    let m = self.pop()?;
                    match (m, n) {
                        (Value::Str(m), Value::Str(n)) => self.stack.push(Value::Global(m, n)),
                        _ => return Err(bad(self.label, "corrupt pickle (STACK_GLOBAL)")),
                    }
                }
                b't' => {
                    let items = self.pop_mark()?;
                    self.stack.push(Value::Tuple(items));
                }
                0x85..=0x87 => {
                    let n = (op - 0x84) as usize;
                    if self.stack.len() < n {
                        return Err(bad(self.label, "pickle stack underflow"));
                    }
                    let items = self.stack.split_off(self.stack.len() - n);
                    self.stack.push(Value::Tuple(items));
                }
                b'Q' => {
                    let pid = self.pop()?;
                    let v = match pid {
                        Value::Tuple(xs) if xs.len() >= 3 => match (&xs[1], &xs[2]) {
                            (Value::Global(_, ty), Value::Str(key)) => {
                                let kind = storage_kind(ty).ok_or_else(|| {
                                    bad(self.label, format!("unsupported storage type {ty}"))
                                })?;
                                Value::Storage {
                                    key: key.clone(),
                                    kind,
                                }
                            }
                            _ => return Err(bad(self.label, "unsupported persistent id")),
                        },
                        _ => return Err(bad(self.label, "unsupported persistent id")),
                    };
                    self.stack.push(v);
                }
                b'R' => {
                    let args = self.pop()?;
                    let f = self.pop()?;
                    let args = match args {
                        Value::Tuple(a) => a,
                        other => vec![other],
                    };
                    let v = self.reduce(f, args);
                    self.stack.push(v);
                }
                0x81 => {
                    // NEWOBJ: cls, args
                    self.pop()?;
                    self.pop()?;
                    self.stack.push(Value::Object);
                }
                b'b' => {
                    // BUILD: state is ignored (e.g. the state dict's `_metadata`).
                    self.pop()?;
                }
                b's' => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    match self.stack.last_mut() {
                        Some(Value::Dict(d)) => d.push((k, v)),
                        _ => return Err(bad(self.label, "corrupt pickle (SETITEM)")),
                    }
                }
                b'u' => {
                    let items = self.pop_mark()?;
                    match self.stack.last_mut() {
                        Some(Value::Dict(d)) => {
                            let mut it = items.into_iter();
                            while let (Some(k), Some(v)) = (it.next(), it.next()) {
                                d.push((k, v));
                            }
                        }
                        _ => return Err(bad(self.label, "corrupt pickle (SETITEMS)")),
                    }
                }
                b'a' => {
                    let v = self.pop()?;
                    if let Some(Value::List(l)) = self.stack.last_mut() {
                        l.push(v);
                    }
                }
                b'e' => {
                    let items = self.pop_mark()?;
                    if let Some(Value::List(l)) = self.stack.last_mut() {
                        l.extend(items);
                    }
                }
                other => {
                    return Err(bad(
                        self.label,
                        format!("unsupported pickle opcode 0x{other:02x}"),
                    ))
                }
            }
        }
    }
}

/// Collects `(dotted name, tensor ref)` from nested dicts.
fn collect(v: &Value, prefix: &str, out: &mut Vec<(String, TensorRef)>) {
    if let Value::Dict(items) = v {
        for (k, v) in items {
            let key = match k {
                Value::Str(s) => s.clone(),
                Value::Int(i) => i.to_string(),
                _ => continue,
            };
            let name = if prefix.is_empty() {
                key
            } else {
                format!("{prefix}.{key}")
            };
            match v {
                Value::Tensor(t) => out.push((name, (**t).clone())),
                Value::Dict(_) => collect(v, &name, out),
                _ => {}
            }
        }
    }
}

/// The state dict inside a checkpoint: the whole dict, or its `params` / `state_dict` entry.
fn state_dict(root: &Value) -> Option<&Value> {
    if let Value::Dict(items) = root {
        for wanted in ["params", "state_dict", "model"] {
            for (k, v) in items {
                if matches!(k, Value::Str(s) if s == wanted) && matches!(v, Value::Dict(_)) {
                    return Some(v);
                }
            }
        }
        return Some(root);
    }
    None
}

/// Reads the tensors of a PyTorch checkpoint, strips a DataParallel `module.` prefix and returns
/// them (float storages as they are) sorted by name.
pub fn read_pth(path: &Path) -> Result<Vec<(String, Tensor)>> {
    let label = path.display().to_string();
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut zip = zip::ZipArchive::new(file).map_err(|_| {
        bad(
            &label,
            "not a torch.save zip archive (checkpoints from PyTorch < 1.6 must be re-saved \
             with a newer PyTorch)",
        )
    })?;
    let names: Vec<String> = zip.file_names().map(str::to_string).collect();
    let pkl = names
        .iter()
        .find(|n| n.ends_with("/data.pkl") || n.as_str() == "data.pkl")
        .cloned()
        .ok_or_else(|| bad(&label, "no data.pkl in the archive"))?;
    let stem = pkl.trim_end_matches("data.pkl").to_string();
    let mut read = |name: &str| -> Result<Vec<u8>> {
        let mut f = zip
            .by_name(name)
            .map_err(|_| bad(&label, format!("archive entry {name} missing")))?;
        let mut buf = Vec::new();
        f.read_to_end(&mut buf).map_err(|e| Error::io(path, e))?;
        Ok(buf)
    };
    if names.iter().any(|n| *n == format!("{stem}byteorder")) {
        let bo = read(&format!("{stem}byteorder"))?;
        if bo.trim_ascii() != b"little" {
            return Err(bad(&label, "big-endian checkpoints are not supported"));
        }
    }
    let data = read(&pkl)?;
    let root = Machine {
        data: &data,
        pos: 0,
        stack: vec![],
        marks: vec![],
        memo: HashMap::new(),
        label: &label,
    }
    .run()?;
    let sd = state_dict(&root).ok_or_else(|| bad(&label, "the checkpoint holds no dict"))?;
    let mut refs = Vec::new();
    collect(sd, "", &mut refs);
    if refs.is_empty() {
        return Err(bad(&label, "the checkpoint holds no tensors"));
    }
    let mut out = Vec::new();
    for (name, r) in refs {
        let bytes = read(&format!("{stem}data/{}", r.key))?;
        let elt = r.kind.elt_size_in_bytes();
        let numel = (bytes.len() / elt) as i64;
        let storage = Tensor::f_from_data_size(&bytes, &[numel], r.kind)?;
        let needed = r.offset
            + r.size
                .iter()
                .zip(&r.stride)
                .map(|(s, st)| (s - 1).max(0) * st)
                .sum::<i64>()
            + 1;
        if r.size.contains(&0) {
            out.push((
                strip_prefixes(&name).to_string(),
                Tensor::zeros(&r.size, (r.kind, tch::Device::Cpu)),
            ));
            continue;
        }
        if needed > numel {
            return Err(bad(
                &label,
                format!("tensor {name} points outside its storage"),
            ));
        }
        let t = storage
            .f_as_strided(&r.size, &r.stride, Some(r.offset))?
            .f_contiguous()?;
        out.push((strip_prefixes(&name).to_string(), t));
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    Ok(out)
}

/// Drops a DataParallel/DDP `module.` prefix.
pub fn strip_prefixes(name: &str) -> &str {
    name.strip_prefix("module.").unwrap_or(name)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(name: &str) -> std::path::PathBuf {
        std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR"))
            .join("tests/data")
            .join(name)
    }

    #[test]
    fn reads_flat_and_wrapped_checkpoints() {
        for f in ["tiny_flat.pth", "tiny_wrapped.pth"] {
            let t = read_pth(&data(f)).unwrap();
            let names: Vec<&str> = t.iter().map(|(n, _)| n.as_str()).collect();
            assert_eq!(names, vec!["a.bias", "a.weight"], "{f}");
            assert_eq!(t[1].1.size(), vec![2, 3]);
            let w: Vec<f32> = Vec::try_from(t[1].1.flatten(0, -1)).unwrap();
            assert_eq!(w, vec![-1.0, -0.5, 0.0, 0.5, 1.0, 1.5]);
            let b: Vec<f32> = Vec::try_from(&t[0].1).unwrap();
            assert_eq!(b, vec![0.25, -0.5, 2.0]);
        }
    }

    #[test]
    fn rejects_non_checkpoints() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.pth");
        std::fs::write(&p, b"not a zip").unwrap();
        assert!(matches!(read_pth(&p), Err(Error::Weights { .. })));
        assert!(matches!(
            read_pth(&dir.path().join("nope.pth")),
            Err(Error::Io { .. })
        ));
    }
}
