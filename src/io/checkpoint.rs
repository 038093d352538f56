//! PyTorch zip checkpoints (`torch.save`, format ≥ 1.6) read without executing anything.
//!
//! The archive holds `<prefix>/data.pkl` (a pickle), `<prefix>/data/<key>` (one raw
//! little-endian blob per tensor storage) and `<prefix>/version`. The pickle is run by a
//! small interpreter that knows only the opcodes such files use and only a handful of
//! globals (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
//! `torch._utils._rebuild_parameter` and the `torch.*Storage` types); anything else is
//! refused with an error naming it. Every size is checked before anything is allocated,
//! and objects live in a flat arena, so hostile input can neither recurse nor balloon.

use std::collections::HashMap;
use std::fs::File;
use std::io::Read;
use std::path::Path;
use std::rc::Rc;

use crate::error::{Error, Result};
use crate::tensor::HostTensor;

// ---------------------------------------------------------------------------------------
// State dict

/// An ordered map from tensor name to float32 tensor (the order of the file).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct StateDict {
    entries: Vec<(String, HostTensor)>,
    index: HashMap<String, usize>,
}

impl StateDict {
    pub fn new() -> Self {
        Self::default()
    }
    /// Insert or replace (a replaced entry keeps its position). Returns the old tensor.
    pub fn insert(&mut self, name: impl Into<String>, t: HostTensor) -> Option<HostTensor> {
        let name = name.into();
        if let Some(&i) = self.index.get(&name) {
            return Some(std::mem::replace(&mut self.entries[i].1, t));
        }
        self.index.insert(name.clone(), self.entries.len());
        self.entries.push((name, t));
        None
    }
    pub fn get(&self, name: &str) -> Option<&HostTensor> {
        self.index.get(name).map(|&i| &self.entries[i].1)
    }
    pub fn contains(&self, name: &str) -> bool {
        self.index.contains_key(name)
    }
    /// Remove an entry (O(n): positions of later entries shift).
    pub fn remove(&mut self, name: &str) -> Option<HostTensor> {
        let i = self.index.remove(name)?;
        let (_, t) = self.entries.remove(i);
        for (j, (n, _)) in self.entries.iter().enumerate().skip(i) {
            self.index.insert(n.clone(), j);
        }
        Some(t)
    }
    pub fn len(&self) -> usize {
        self.entries.len()
    }
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }
    pub fn iter(&self) -> impl Iterator<Item = (&str, &HostTensor)> {
        self.entries.iter().map(|(n, t)| (n.as_str(), t))
    }
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.entries.iter().map(|(n, _)| n.as_str())
    }
    pub fn into_vec(self) -> Vec<(String, HostTensor)> {
        self.entries
    }
    /// Total number of float values in all tensors.
    pub fn num_values(&self) -> usize {
        self.entries.iter().map(|(_, t)| t.data.len()).sum()
    }
}

impl FromIterator<(String, HostTensor)> for StateDict {
    fn from_iter<I: IntoIterator<Item = (String, HostTensor)>>(iter: I) -> Self {
        let mut sd = StateDict::new();
        for (n, t) in iter {
            sd.insert(n, t);
        }
        sd
    }
}

/// Strip the `module.` prefix that `DataParallel` adds. Fails if stripping makes two names collide.
pub fn normalise_state_dict(sd: StateDict) -> Result<StateDict> {
    let mut out = StateDict::new();
    for (name, t) in sd.into_vec() {
        let stripped = name.strip_prefix("module.").map(str::to_owned).unwrap_or(name);
        if out.contains(&stripped) {
            return Err(Error::tensor(stripped, "appears both with and without the `module.` prefix"));
        }
        out.insert(stripped, t);
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------
// Limits

/// Largest `data.pkl` accepted (real ones are well under 1 MiB).
const MAX_PICKLE_BYTES: u64 = 64 << 20;
/// Caps on interpreter state.
const MAX_STACK: usize = 1 << 22;
const MAX_MEMO: usize = 1 << 22;
const MAX_OBJECTS: usize = 1 << 22;
const MAX_CONTAINER_ITEMS: usize = 1 << 23;
/// Largest number of tensor dimensions accepted.
const MAX_NDIM: usize = 16;
/// Total float values materialised from one checkpoint (1 GiB of f32).
const MAX_TOTAL_VALUES: usize = 1 << 28;

// ---------------------------------------------------------------------------------------
// Pickle values

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum DType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
}

impl DType {
    fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::F16 | DType::BF16 => 2,
        }
    }
    fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
    }
    fn name(self) -> &'static str {
        match self {
            DType::F32 => "float32",
            DType::F64 => "float64",
            DType::F16 => "float16",
            DType::BF16 => "bfloat16",
            DType::I64 => "int64",
            DType::I32 => "int32",
        }
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    Storage(DType),
}

fn resolve_global(module: &str, name: &str) -> Option<Global> {
    Some(match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", "FloatStorage") => Global::Storage(DType::F32),
        ("torch", "DoubleStorage") => Global::Storage(DType::F64),
        ("torch", "HalfStorage") => Global::Storage(DType::F16),
        ("torch", "BFloat16Storage") => Global::Storage(DType::BF16),
        ("torch", "LongStorage") => Global::Storage(DType::I64),
        ("torch", "IntStorage") => Global::Storage(DType::I32),
        _ => return None,
    })
}

/// A value on the pickle stack. Containers live in the interpreter's arena and are
/// referred to by index, so values never own each other (no recursion anywhere).
#[derive(Clone, Debug)]
#[allow(dead_code)] // payloads of scalars are parsed for validity but not all are consumed
enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Bytes(Rc<[u8]>),
    Global(Global),
    Obj(usize),
}

#[derive(Clone, Debug, PartialEq, Eq, Hash)]
enum Key {
    Str(Rc<str>),
    Int(i64),
}

#[derive(Debug, Default)]
struct Dict {
    items: Vec<(Value, Value)>,
    index: HashMap<Key, usize>,
}

#[derive(Clone, Debug)]
struct StorageRef {
    dtype: DType,
    key: Rc<str>,
    numel: usize,
}

#[derive(Clone, Debug)]
struct TensorRef {
    storage: StorageRef,
    offset: usize,
    size: Vec<usize>,
    stride: Vec<usize>,
}

#[derive(Debug)]
enum Obj {
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Dict),
    Storage(StorageRef),
    Tensor(TensorRef),
}

// ---------------------------------------------------------------------------------------
// Interpreter

struct Machine<'a> {
    code: &'a [u8],
    pos: usize,
    /// Offset of the opcode being executed (for error messages).
    op_pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    arena: Vec<Obj>,
    items: usize,
}

type PResult<T> = std::result::Result<T, String>;

impl<'a> Machine<'a> {
    fn new(code: &'a [u8]) -> Self {
        Machine {
            code,
            pos: 0,
            op_pos: 0,
            stack: Vec::new(),
            marks: Vec::new(),
            memo: HashMap::new(),
            arena: Vec::new(),
            items: 0,
        }
    }

    fn take(&mut self, n: usize) -> PResult<&'a [u8]> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.code.len())
            .ok_or_else(|| format!("pickle truncated: opcode needs {n} more bytes, {} left", self.code.len() - self.pos))?;
        let s = &self.code[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> PResult<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> PResult<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> PResult<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> PResult<u64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn line(&mut self) -> PResult<&'a str> {
        let rest = &self.code[self.pos..];
        let lim = rest.len().min(1024);
        let n = rest[..lim]
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("unterminated or over-long text argument")?;
        let s = std::str::from_utf8(&rest[..n]).map_err(|_| "text argument is not UTF-8")?;
        self.pos += n + 1;
        Ok(s)
    }
    fn string(&mut self, n: u64) -> PResult<Value> {
        let n = usize::try_from(n).map_err(|_| "string length too large".to_string())?;
        let b = self.take(n)?;
        let s = std::str::from_utf8(b).map_err(|_| "string is not valid UTF-8")?;
        Ok(Value::Str(Rc::from(s)))
    }

    fn push(&mut self, v: Value) -> PResult<()> {
        if self.stack.len() >= MAX_STACK {
            return Err("pickle stack too deep".into());
        }
        self.stack.push(v);
        Ok(())
    }
    fn pop(&mut self) -> PResult<Value> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err("pickle stack underflow".into());
        }
        self.stack.pop().ok_or_else(|| "pickle stack underflow".into())
    }
    fn pop_mark(&mut self) -> PResult<Vec<Value>> {
        let m = self.marks.pop().ok_or("opcode needs a MARK but none is set")?;
        if m > self.stack.len() {
            return Err("corrupt MARK".into());
        }
        Ok(self.stack.split_off(m))
    }
    fn alloc(&mut self, o: Obj) -> PResult<Value> {
        if self.arena.len() >= MAX_OBJECTS {
            return Err("too many objects in pickle".into());
        }
        self.arena.push(o);
        Ok(Value::Obj(self.arena.len() - 1))
    }
    fn count_items(&mut self, n: usize) -> PResult<()> {
        self.items = self.items.saturating_add(n);
        if self.items > MAX_CONTAINER_ITEMS {
            return Err("too many container items in pickle".into());
        }
        Ok(())
    }
    fn memo_put(&mut self, idx: u32) -> PResult<()> {
        let v = self.stack.last().cloned().ok_or("memo store on an empty stack")?;
        if self.memo.len() >= MAX_MEMO && !self.memo.contains_key(&idx) {
            return Err("pickle memo too large".into());
        }
        self.memo.insert(idx, v);
        Ok(())
    }
    fn memo_get(&mut self, idx: u32) -> PResult<()> {
        let v = self
            .memo
            .get(&idx)
            .cloned()
            .ok_or_else(|| format!("memo entry {idx} used before it was stored"))?;
        self.push(v)
    }
    fn tuple(&mut self, items: Vec<Value>) -> PResult<Value> {
        self.count_items(items.len())?;
        self.alloc(Obj::Tuple(items))
    }

    fn kind(&self, v: &Value) -> &'static str {
        match v {
            Value::None => "None",
            Value::Bool(_) => "bool",
            Value::Int(_) => "int",
            Value::Float(_) => "float",
            Value::Str(_) => "str",
            Value::Bytes(_) => "bytes",
            Value::Global(_) => "global",
            Value::Obj(i) => match self.arena.get(*i) {
                Some(Obj::Tuple(_)) => "tuple",
                Some(Obj::List(_)) => "list",
                Some(Obj::Dict(_)) => "dict",
                Some(Obj::Storage(_)) => "storage",
                Some(Obj::Tensor(_)) => "tensor",
                None => "invalid",
            },
        }
    }

    /// The items of a tuple (or list) value, borrowed: callers clone only what they keep,
    /// so a huge tuple passed again and again costs nothing per use.
    fn tuple_items(&self, v: &Value, what: &str) -> PResult<&[Value]> {
        match v {
            Value::Obj(i) => match self.arena.get(*i) {
                Some(Obj::Tuple(t)) | Some(Obj::List(t)) => Ok(t),
                _ => Err(format!("{what}: expected a tuple, found a {}", self.kind(v))),
            },
            _ => Err(format!("{what}: expected a tuple, found a {}", self.kind(v))),
        }
    }

    fn set_items(&mut self, target: &Value, kvs: Vec<Value>) -> PResult<()> {
        if !kvs.len().is_multiple_of(2) {
            return Err("SETITEMS with an odd number of values".into());
        }
        self.count_items(kvs.len() / 2)?;
        let Value::Obj(i) = target else {
            return Err(format!("SETITEM on a {}, not a dict", self.kind(target)));
        };
        let kind = self.kind(target);
        let Some(Obj::Dict(d)) = self.arena.get_mut(*i) else {
            return Err(format!("SETITEM on a {kind}, not a dict"));
        };
        let mut it = kvs.into_iter();
        while let (Some(k), Some(v)) = (it.next(), it.next()) {
            let key = match &k {
                Value::Str(s) => Some(Key::Str(s.clone())),
                Value::Int(n) => Some(Key::Int(*n)),
                _ => None,
            };
            match key.as_ref().and_then(|key| d.index.get(key).copied()) {
                Some(pos) => d.items[pos].1 = v,
                None => {
                    if let Some(key) = key {
                        d.index.insert(key, d.items.len());
                    }
                    d.items.push((k, v));
                }
            }
        }
        Ok(())
    }

    fn append(&mut self, target: &Value, vals: Vec<Value>) -> PResult<()> {
        self.count_items(vals.len())?;
        let kind = self.kind(target);
        match target {
            Value::Obj(i) => match self.arena.get_mut(*i) {
                Some(Obj::List(l)) => {
                    l.extend(vals);
                    Ok(())
                }
                _ => Err(format!("APPEND on a {kind}, not a list")),
            },
            _ => Err(format!("APPEND on a {kind}, not a list")),
        }
    }

    fn as_index(&self, v: &Value, what: &str) -> PResult<usize> {
        match v {
            Value::Int(n) if *n >= 0 => usize::try_from(*n).map_err(|_| format!("{what} {n} too large")),
            Value::Int(n) => Err(format!("{what} is negative ({n})")),
            _ => Err(format!("{what}: expected an int, found a {}", self.kind(v))),
        }
    }

    fn persistent_load(&mut self, pid: Value) -> PResult<Value> {
        let t = self.tuple_items(&pid, "persistent id")?;
        if t.len() != 5 {
            return Err(format!(
                "persistent id must be a 5-tuple ('storage', type, key, location, numel), has {} items",
                t.len()
            ));
        }
        let t = t.to_vec();
        match &t[0] {
            Value::Str(s) if &**s == "storage" => {}
            _ => return Err("persistent id does not start with 'storage'".into()),
        }
        let Value::Global(Global::Storage(dtype)) = t[1] else {
            return Err(format!(
                "persistent id storage type is a {}, not a torch storage class",
                self.kind(&t[1])
            ));
        };
        let Value::Str(key) = &t[2] else {
            return Err(format!("storage key is a {}, not a str", self.kind(&t[2])));
        };
        if !matches!(t[3], Value::Str(_)) {
            return Err("storage location is not a str".into());
        }
        let numel = self.as_index(&t[4], "storage element count")?;
        if numel.checked_mul(dtype.size()).is_none() {
            return Err(format!("storage element count {numel} too large"));
        }
        let s = StorageRef {
            dtype,
            key: key.clone(),
            numel,
        };
        self.alloc(Obj::Storage(s))
    }

    fn int_tuple(&self, v: &Value, what: &str) -> PResult<Vec<usize>> {
        let items = self.tuple_items(v, what)?;
        if items.len() > MAX_NDIM {
            return Err(format!("{what} has {} dimensions (at most {MAX_NDIM} supported)", items.len()));
        }
        items.iter().map(|x| self.as_index(x, what)).collect()
    }

    fn call(&mut self, f: Value, args: Value) -> PResult<Value> {
        let Value::Global(g) = f else {
            return Err(format!("REDUCE on a {}, which is not callable", self.kind(&f)));
        };
        let all = self.tuple_items(&args, "call arguments")?;
        let n_args = all.len();
        // at most 4 arguments are looked at: clone only those
        let args: Vec<Value> = all.iter().take(4).cloned().collect();
        match g {
            Global::OrderedDict => {
                if n_args != 0 {
                    return Err("collections.OrderedDict called with arguments".into());
                }
                self.alloc(Obj::Dict(Dict::default()))
            }
            Global::RebuildTensorV2 => {
                if n_args < 4 {
                    return Err(format!("_rebuild_tensor_v2 needs at least 4 arguments, got {n_args}"));
                }
                let storage = match &args[0] {
                    Value::Obj(i) => match self.arena.get(*i) {
                        Some(Obj::Storage(s)) => s.clone(),
                        _ => {
                            return Err(format!(
                                "_rebuild_tensor_v2: first argument is a {}, not a storage",
                                self.kind(&args[0])
                            ));
                        }
                    },
                    other => {
                        return Err(format!(
                            "_rebuild_tensor_v2: first argument is a {}, not a storage",
                            self.kind(other)
                        ));
                    }
                };
                let offset = self.as_index(&args[1], "tensor storage offset")?;
                let size = self.int_tuple(&args[2], "tensor size")?;
                let stride = self.int_tuple(&args[3], "tensor stride")?;
                if size.len() != stride.len() {
                    return Err(format!("tensor size has {} dimensions but stride has {}", size.len(), stride.len()));
                }
                self.alloc(Obj::Tensor(TensorRef {
                    storage,
                    offset,
                    size,
                    stride,
                }))
            }
            Global::RebuildParameter => match args.first() {
                Some(v @ Value::Obj(i)) if matches!(self.arena.get(*i), Some(Obj::Tensor(_))) => Ok(v.clone()),
                _ => Err("_rebuild_parameter: first argument is not a tensor".into()),
            },
            Global::Storage(d) => Err(format!("calling the storage class for {} is not supported", d.name())),
        }
    }

    fn run(&mut self) -> PResult<Value> {
        loop {
            self.op_pos = self.pos;
            let byte = self.u8().map_err(|_| "pickle ends without STOP".to_string())?;
            let op = Op::from_byte(byte).ok_or_else(|| format!("unsupported pickle opcode 0x{byte:02x} ({:?})", byte as char))?;
            if op == Op::Stop {
                return self.pop();
            }
            self.step(op)?;
        }
    }

    /// One opcode other than STOP.
    fn step(&mut self, op: Op) -> PResult<()> {
        match op {
            Op::Proto => {
                let p = self.u8()?;
                if !(2..=5).contains(&p) {
                    return Err(format!("unsupported pickle protocol {p}"));
                }
            }
            Op::Frame => {
                self.u64()?; // a length hint only
            }
            Op::Stop => unreachable!("handled by run"),
            Op::Mark => {
                if self.marks.len() >= MAX_STACK {
                    return Err("too many MARKs".into());
                }
                self.marks.push(self.stack.len());
            }
            Op::EmptyDict => {
                let v = self.alloc(Obj::Dict(Dict::default()))?;
                self.push(v)?;
            }
            Op::EmptyList => {
                let v = self.alloc(Obj::List(Vec::new()))?;
                self.push(v)?;
            }
            Op::EmptyTuple => {
                let v = self.tuple(Vec::new())?;
                self.push(v)?;
            }
            Op::None => self.push(Value::None)?,
            Op::NewTrue => self.push(Value::Bool(true))?,
            Op::NewFalse => self.push(Value::Bool(false))?,
            Op::BinUnicode | Op::ShortBinUnicode | Op::BinUnicode8 => {
                let n = self.length(op)?;
                let v = self.string(n)?;
                self.push(v)?;
            }
            Op::ShortBinBytes | Op::BinBytes | Op::BinBytes8 => {
                let n = usize::try_from(self.length(op)?).map_err(|_| "bytes length too large".to_string())?;
                let b = self.take(n)?;
                self.push(Value::Bytes(Rc::from(b)))?;
            }
            Op::BinPut | Op::LongBinPut | Op::Memoize => {
                let i = match op {
                    Op::BinPut => self.u8()? as u32,
                    Op::LongBinPut => self.u32()?,
                    _ => u32::try_from(self.memo.len()).map_err(|_| "memo too large".to_string())?,
                };
                self.memo_put(i)?;
            }
            Op::BinGet | Op::LongBinGet => {
                let i = if op == Op::BinGet { self.u8()? as u32 } else { self.u32()? };
                self.memo_get(i)?;
            }
            Op::BinInt => {
                let v = self.u32()? as i32;
                self.push(Value::Int(v as i64))?;
            }
            Op::BinInt1 => {
                let v = self.u8()?;
                self.push(Value::Int(v as i64))?;
            }
            Op::BinInt2 => {
                let v = self.u16()?;
                self.push(Value::Int(v as i64))?;
            }
            Op::Long1 => {
                let v = self.long1()?;
                self.push(Value::Int(v))?;
            }
            Op::BinFloat => {
                let mut a = [0u8; 8];
                a.copy_from_slice(self.take(8)?);
                self.push(Value::Float(f64::from_be_bytes(a)))?;
            }
            Op::Tuple1 | Op::Tuple2 | Op::Tuple3 => self.tuple_n(op as usize - Op::Tuple1 as usize + 1)?,
            Op::Tuple => {
                let items = self.pop_mark()?;
                let v = self.tuple(items)?;
                self.push(v)?;
            }
            Op::List => {
                let items = self.pop_mark()?;
                self.count_items(items.len())?;
                let v = self.alloc(Obj::List(items))?;
                self.push(v)?;
            }
            Op::Dict => {
                let items = self.pop_mark()?;
                let v = self.alloc(Obj::Dict(Dict::default()))?;
                self.set_items(&v, items)?;
                self.push(v)?;
            }
            _ => self.step_objects(op)?,
        }
        Ok(())
    }

    /// The opcodes that edit containers, the stack, or build objects.
    fn step_objects(&mut self, op: Op) -> PResult<()> {
        match op {
            Op::SetItem => {
                let v = self.pop()?;
                let k = self.pop()?;
                let d = self.stack.last().cloned().ok_or("SETITEM without a dict")?;
                self.set_items(&d, vec![k, v])?;
            }
            Op::SetItems => {
                let kvs = self.pop_mark()?;
                let d = self.stack.last().cloned().ok_or("SETITEMS without a dict")?;
                self.set_items(&d, kvs)?;
            }
            Op::Append => {
                let v = self.pop()?;
                let l = self.stack.last().cloned().ok_or("APPEND without a list")?;
                self.append(&l, vec![v])?;
            }
            Op::Appends => {
                let vals = self.pop_mark()?;
                let l = self.stack.last().cloned().ok_or("APPENDS without a list")?;
                self.append(&l, vals)?;
            }
            Op::Pop => {
                self.pop()?;
            }
            Op::PopMark => {
                self.pop_mark()?;
            }
            Op::Dup => {
                let v = self.stack.last().cloned().ok_or("DUP on an empty stack")?;
                self.push(v)?;
            }
            Op::Global => {
                let module = self.line()?;
                let name = self.line()?;
                let g = resolve_global(module, name).ok_or_else(|| refused_global(module, name))?;
                self.push(Value::Global(g))?;
            }
            Op::StackGlobal => {
                let name = self.pop()?;
                let module = self.pop()?;
                let (Value::Str(m), Value::Str(n)) = (&module, &name) else {
                    return Err("STACK_GLOBAL needs two strings".into());
                };
                let g = resolve_global(m, n).ok_or_else(|| refused_global(m, n))?;
                self.push(Value::Global(g))?;
            }
            Op::Reduce => {
                let args = self.pop()?;
                let f = self.pop()?;
                let v = self.call(f, args)?;
                self.push(v)?;
            }
            Op::Build => {
                // the state (e.g. an OrderedDict's `_metadata`) is not needed
                self.pop()?;
                if self.stack.is_empty() {
                    return Err("BUILD without an object".into());
                }
            }
            Op::BinPersId => {
                let pid = self.pop()?;
                let v = self.persistent_load(pid)?;
                self.push(v)?;
            }
            other => unreachable!("{other:?} is handled by step"),
        }
        Ok(())
    }

    /// The length operand of a string or bytes opcode: 1, 4 or 8 bytes.
    fn length(&mut self, op: Op) -> PResult<u64> {
        Ok(match op {
            Op::ShortBinUnicode | Op::ShortBinBytes => self.u8()? as u64,
            Op::BinUnicode | Op::BinBytes => self.u32()? as u64,
            _ => self.u64()?,
        })
    }

    /// LONG1: a little-endian two's-complement integer of at most 8 bytes.
    fn long1(&mut self) -> PResult<i64> {
        let n = self.u8()? as usize;
        if n > 8 {
            return Err(format!("integer of {n} bytes is too large"));
        }
        let b = self.take(n)?;
        let mut v: i64 = 0;
        for (k, &byte) in b.iter().enumerate() {
            v |= (byte as i64) << (8 * k);
        }
        if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
            v -= 1i64 << (8 * n);
        }
        Ok(v)
    }

    /// TUPLE1..3: the top `n` values become a tuple.
    fn tuple_n(&mut self, n: usize) -> PResult<()> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() < floor + n {
            return Err("pickle stack underflow".into());
        }
        let items = self.stack.split_off(self.stack.len() - n);
        let v = self.tuple(items)?;
        self.push(v)
    }
}

/// Declares [`Op`] and its byte values in one table.
macro_rules! pickle_ops {
    ($($name:ident = $byte:expr),* $(,)?) => {
        /// The pickle opcodes the interpreter knows (protocols 2 to 5, what
        /// `torch.save` writes); any other byte is refused.
        #[derive(Clone, Copy, Debug, PartialEq, Eq)]
        #[repr(u8)]
        enum Op {
            $($name = $byte),*
        }

        impl Op {
            fn from_byte(b: u8) -> Option<Op> {
                match b {
                    $(x if x == $byte => Some(Op::$name),)*
                    _ => None,
                }
            }
        }
    };
}

pickle_ops! {
    Proto = 0x80, Frame = 0x95, Stop = b'.', Mark = b'(',
    EmptyDict = b'}', EmptyList = b']', EmptyTuple = b')',
    None = b'N', NewTrue = 0x88, NewFalse = 0x89,
    BinUnicode = b'X', ShortBinUnicode = 0x8c, BinUnicode8 = 0x8d,
    ShortBinBytes = b'C', BinBytes = b'B', BinBytes8 = 0x8e,
    BinPut = b'q', LongBinPut = b'r', Memoize = 0x94, BinGet = b'h', LongBinGet = b'j',
    BinInt = b'J', BinInt1 = b'K', BinInt2 = b'M', Long1 = 0x8a, BinFloat = b'G',
    Tuple1 = 0x85, Tuple2 = 0x86, Tuple3 = 0x87, Tuple = b't', List = b'l', Dict = b'd',
    SetItem = b's', SetItems = b'u', Append = b'a', Appends = b'e',
    Pop = b'0', PopMark = b'1', Dup = b'2',
    Global = b'c', StackGlobal = 0x93, Reduce = b'R', Build = b'b', BinPersId = b'Q',
}

fn refused_global(module: &str, name: &str) -> String {
    let show = |s: &str| s.chars().take(80).collect::<String>();
    format!(
        "refusing pickle global `{}.{}` (only collections.OrderedDict, torch._utils._rebuild_tensor_v2, \
         torch._utils._rebuild_parameter and torch.*Storage are allowed)",
        show(module),
        show(name)
    )
}

// ---------------------------------------------------------------------------------------
// Archive access and tensor materialisation

/// Reads the archive entry `name`, refusing more than `limit` bytes. Entries are stored
/// (not compressed), so none can hold more than the archive's `archive_len` bytes: the
/// buffer reserved up front is bounded by that, whatever size the entry's header claims.
fn read_entry(archive: &mut zip::ZipArchive<File>, name: &str, limit: u64, archive_len: u64, path: &Path) -> Result<Vec<u8>> {
    let mut f = archive
        .by_name(name)
        .map_err(|e| Error::format(path, None, format!("checkpoint entry `{name}`: {e}")))?;
    let declared = f.size();
    if declared > limit {
        return Err(Error::format(
            path,
            None,
            format!("checkpoint entry `{name}` is {declared} bytes, more than the {limit} expected"),
        ));
    }
    let mut buf = Vec::with_capacity(declared.min(archive_len).min(64 << 20) as usize);
    f.by_ref().take(limit + 1).read_to_end(&mut buf).map_err(|e| {
        Error::format(
            path,
            None,
            format!("checkpoint entry `{name}` cannot be read (truncated or compressed?): {e}"),
        )
    })?;
    if buf.len() as u64 > limit {
        return Err(Error::format(
            path,
            None,
            format!("checkpoint entry `{name}` is larger than the {limit} bytes expected"),
        ));
    }
    Ok(buf)
}

/// Decoded storage: float data, or a marker for integer storages (never decoded).
enum Decoded {
    Float(Vec<f32>),
    Int,
}

/// Little-endian floating-point element formats of tensor files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum FloatFormat {
    F32,
    F64,
    F16,
    BF16,
}

/// Decodes little-endian elements of `format` to f32 (a trailing partial
/// element is ignored; callers check sizes).
pub(crate) fn decode_le_floats(bytes: &[u8], format: FloatFormat) -> Vec<f32> {
    match format {
        FloatFormat::F32 => bytes
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        FloatFormat::F64 => bytes
            .chunks_exact(8)
            .map(|b| {
                let mut a = [0u8; 8];
                a.copy_from_slice(b);
                f64::from_le_bytes(a) as f32
            })
            .collect(),
        FloatFormat::F16 => bytes
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        FloatFormat::BF16 => bytes
            .chunks_exact(2)
            .map(|b| f32::from_bits((u16::from_le_bytes([b[0], b[1]]) as u32) << 16))
            .collect(),
    }
}

fn decode_storage(bytes: &[u8], dtype: DType) -> Decoded {
    let format = match dtype {
        DType::F32 => FloatFormat::F32,
        DType::F64 => FloatFormat::F64,
        DType::F16 => FloatFormat::F16,
        DType::BF16 => FloatFormat::BF16,
        DType::I64 | DType::I32 => return Decoded::Int,
    };
    Decoded::Float(decode_le_floats(bytes, format))
}

/// Gather `t`'s elements from `data` honouring offset and strides (bounds already checked).
fn gather(data: &[f32], t: &TensorRef, numel: usize) -> Vec<f32> {
    let nd = t.size.len();
    // Contiguous row-major?
    let mut contiguous = true;
    let mut expect = 1usize;
    for d in (0..nd).rev() {
        if t.size[d] != 1 && t.stride[d] != expect {
            contiguous = false;
        }
        expect = expect.saturating_mul(t.size[d]);
    }
    if contiguous {
        return data[t.offset..t.offset + numel].to_vec();
    }
    let mut out = Vec::with_capacity(numel);
    let mut idx = vec![0usize; nd];
    for _ in 0..numel {
        let mut off = t.offset;
        for (i, st) in idx.iter().zip(&t.stride) {
            off += i * st;
        }
        out.push(data[off]);
        for d in (0..nd).rev() {
            idx[d] += 1;
            if idx[d] < t.size[d] {
                break;
            }
            idx[d] = 0;
        }
    }
    out
}

/// Number of elements of `t` and a bounds check against its storage.
fn check_tensor(t: &TensorRef, name: &str) -> Result<usize> {
    let numel = t
        .size
        .iter()
        .try_fold(1usize, |a, &s| a.checked_mul(s))
        .filter(|&n| n <= MAX_TOTAL_VALUES)
        .ok_or_else(|| Error::tensor(name, format!("size {:?} is too large", t.size)))?;
    if numel == 0 {
        return Ok(0);
    }
    let mut last = t.offset;
    for (&s, &st) in t.size.iter().zip(&t.stride) {
        last = (s - 1)
            .checked_mul(st)
            .and_then(|x| last.checked_add(x))
            .ok_or_else(|| Error::tensor(name, "stride overflow"))?;
    }
    if last >= t.storage.numel {
        return Err(Error::tensor(
            name,
            format!(
                "size {:?}, stride {:?}, offset {} reach element {last} of a storage with {} elements",
                t.size, t.stride, t.offset, t.storage.numel
            ),
        ));
    }
    Ok(numel)
}

/// Load the float tensors of a PyTorch zip checkpoint, in file order.
///
/// Uses the `model` (or `state_dict`) entry of the top-level dict if present, otherwise the
/// top-level dict itself when it is a state dict. Float32 tensors are returned as they are,
/// float64/float16/bfloat16 converted to float32; integer tensors (BatchNorm
/// `num_batches_tracked`) are dropped. Names are returned unchanged (see
/// [`normalise_state_dict`] for the `module.` prefix).
pub fn load_torch_checkpoint(path: &Path) -> Result<StateDict> {
    let file = File::open(path).map_err(|e| Error::io(path, e))?;
    let len = file.metadata().map_err(|e| Error::io(path, e))?.len();
    let mut archive = zip::ZipArchive::new(file).map_err(|e| {
        Error::format(
            path,
            None,
            format!("not a readable zip archive (truncated or not a PyTorch ≥1.6 checkpoint?): {e}"),
        )
    })?;

    let pkl_name = archive
        .file_names()
        .filter(|n| *n == "data.pkl" || (n.ends_with("/data.pkl") && n.matches('/').count() == 1))
        .min_by_key(|n| n.len())
        .map(str::to_owned)
        .ok_or_else(|| Error::format(path, None, "zip archive has no `<name>/data.pkl`: not a PyTorch checkpoint"))?;
    let prefix = pkl_name.strip_suffix("data.pkl").unwrap_or("").to_owned();

    let bo_name = format!("{prefix}byteorder");
    if archive.index_for_name(&bo_name).is_some() {
        let bo = read_entry(&mut archive, &bo_name, 64, len, path)?;
        if bo.trim_ascii() != b"little" {
            return Err(Error::format(
                path,
                None,
                format!("byte order `{}` is not supported (only little)", String::from_utf8_lossy(&bo)),
            ));
        }
    }

    let code = read_entry(&mut archive, &pkl_name, MAX_PICKLE_BYTES, len, path)?;
    let mut m = Machine::new(&code);
    let top = m
        .run()
        .map_err(|e| Error::format(path, None, format!("{pkl_name} at byte {}: {e}", m.op_pos)))?;
    let fail = |msg: String| Error::format(path, None, format!("{pkl_name}: {msg}"));

    let dict_of = |v: &Value| -> Option<&Dict> {
        match v {
            Value::Obj(i) => match m.arena.get(*i) {
                Some(Obj::Dict(d)) => Some(d),
                _ => None,
            },
            _ => None,
        }
    };
    let is_tensor = |v: &Value| matches!(v, Value::Obj(i) if matches!(m.arena.get(*i), Some(Obj::Tensor(_))));
    let top_dict = dict_of(&top).ok_or_else(|| fail(format!("top-level object is a {}, expected a dict", m.kind(&top))))?;
    let mut sd_dict = None;
    for want in ["model", "state_dict"] {
        if let Some(&i) = top_dict.index.get(&Key::Str(Rc::from(want))) {
            let v = &top_dict.items[i].1;
            sd_dict = Some(dict_of(v).ok_or_else(|| fail(format!("top-level `{want}` entry is a {}, expected a dict", m.kind(v))))?);
            break;
        }
    }
    let sd_dict = match sd_dict {
        Some(d) => d,
        None if !top_dict.items.is_empty() && top_dict.items.iter().all(|(_, v)| is_tensor(v)) => top_dict,
        None => {
            let keys: Vec<String> = top_dict
                .items
                .iter()
                .take(8)
                .map(|(k, _)| match k {
                    Value::Str(s) => format!("`{}`", s.chars().take(40).collect::<String>()),
                    other => m.kind(other).to_string(),
                })
                .collect();
            return Err(fail(format!(
                "no `model` entry and the top-level dict is not a state dict (keys: {})",
                keys.join(", ")
            )));
        }
    };

    let mut cache: HashMap<Rc<str>, (DType, Rc<Decoded>)> = HashMap::new();
    let mut out = StateDict::new();
    let mut total = 0usize;
    for (k, v) in &sd_dict.items {
        let Value::Str(name) = k else {
            return Err(fail(format!("state dict key is a {}, not a str", m.kind(k))));
        };
        let name: &str = name;
        let t = match v {
            Value::Obj(i) => match m.arena.get(*i) {
                Some(Obj::Tensor(t)) => t,
                _ => {
                    return Err(fail(format!("state dict entry `{name}` is a {}, not a tensor", m.kind(v))));
                }
            },
            _ => {
                return Err(fail(format!("state dict entry `{name}` is a {}, not a tensor", m.kind(v))));
            }
        };
        let numel = check_tensor(t, name).map_err(|e| fail(e.to_string()))?;
        let st = &t.storage;
        let decoded = match cache.get(&st.key) {
            Some((dt, d)) => {
                if *dt != st.dtype {
                    return Err(fail(format!(
                        "storage `{}` is used as both {} and {}",
                        st.key,
                        dt.name(),
                        st.dtype.name()
                    )));
                }
                d.clone()
            }
            None => {
                let entry = format!("{prefix}data/{}", st.key);
                let want = (st.numel * st.dtype.size()) as u64;
                let bytes = read_entry(&mut archive, &entry, want, len, path)?;
                if bytes.len() as u64 != want {
                    return Err(fail(format!(
                        "storage `{entry}` has {} bytes, but {} {} elements need {want}",
                        bytes.len(),
                        st.numel,
                        st.dtype.name()
                    )));
                }
                let d = Rc::new(if st.dtype.is_float() {
                    decode_storage(&bytes, st.dtype)
                } else {
                    Decoded::Int
                });
                cache.insert(st.key.clone(), (st.dtype, d.clone()));
                d
            }
        };
        let Decoded::Float(data) = &*decoded else {
            continue; // integer tensors (num_batches_tracked) are not needed
        };
        if data.len() != st.numel {
            return Err(fail(format!(
                "storage `{}` is declared with {} elements in one place and {} in another",
                st.key,
                data.len(),
                st.numel
            )));
        }
        total = total.saturating_add(numel);
        if total > MAX_TOTAL_VALUES {
            return Err(fail(format!("checkpoint holds more than {MAX_TOTAL_VALUES} values")));
        }
        // Each value is stored in the file (in 2 bytes at least) unless views overlap or
        // share a storage: allow one value per byte of the file (a few views of one
        // storage, tied weights) and no more, so a few bytes cannot make gigabytes.
        if total as u64 > len {
            return Err(fail(format!(
                "tensor `{name}`: the tensors so far have {total} values, more than a {len}-byte file can hold \
                 (views overlapping their storage?)"
            )));
        }
        let values = gather(data, t, numel);
        if out.contains(name) {
            return Err(fail(format!("tensor `{name}` appears twice")));
        }
        out.insert(
            name,
            HostTensor {
                shape: t.size.clone(),
                data: values,
            },
        );
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(code: &[u8]) -> std::result::Result<(), String> {
        let mut m = Machine::new(code);
        m.run().map(|_| ())
    }

    #[test]
    fn tiny_pickles() {
        // {'a': (1, -2, 3.5)}
        let mut p = vec![0x80, 2, b'}', b'q', 0, 0x8c, 1, b'a', b'K', 1, 0x8a, 1, 0xfe];
        p.push(b'G');
        p.extend_from_slice(&3.5f64.to_be_bytes());
        p.extend_from_slice(&[0x87, b's', b'.']);
        let mut m = Machine::new(&p);
        let top = m.run().unwrap();
        let Value::Obj(i) = top else { panic!() };
        let Obj::Dict(d) = &m.arena[i] else { panic!() };
        let Value::Obj(j) = &d.items[0].1 else { panic!() };
        let Obj::Tuple(t) = &m.arena[*j] else { panic!() };
        assert!(matches!(t[..], [Value::Int(1), Value::Int(-2), Value::Float(f)] if f == 3.5));
    }

    #[test]
    fn hostile_pickles_are_refused() {
        let cases: Vec<(Vec<u8>, &str)> = vec![
            (b"\x80\x02cos\nsystem\n.".to_vec(), "os.system"),
            (b"\x80\x02\x8c\x08builtins\x8c\x04eval\x93.".to_vec(), "builtins.eval"),
            (b"\x80\x02".to_vec(), "without STOP"),
            (b"\x80\x02X\xff\xff\xff\xff".to_vec(), "truncated"),
            (b"\x80\x02h\x05.".to_vec(), "memo entry 5"),
            (b"\x80\x02s.".to_vec(), "underflow"),
            (b"\x80\x02\x8a\x09123456789.".to_vec(), "too large"),
            (b"\x80\x02K\x01K\x02s.".to_vec(), "without a dict"),
            (b"\x80\x02)K\x01a.".to_vec(), "not a list"),
            (b"\x80\x02\x81.".to_vec(), "opcode 0x81"),
            (b"\x80\x09.".to_vec(), "protocol"),
            (b"\x80\x02K\x01Q.".to_vec(), "persistent id"),
            (b"\x80\x02ccollections\nOrderedDict\nK\x01\x85R.".to_vec(), "arguments"),
        ];
        for (code, want) in cases {
            let e = run(&code).expect_err("must be refused");
            println!("{e}");
            assert!(e.contains(want), "{e} (wanted {want})");
        }
        // deep nesting must neither recurse nor crash
        let mut deep = vec![0x80, 2, b')'];
        deep.extend(std::iter::repeat_n(0x85u8, 200_000));
        deep.push(b'.');
        assert!(run(&deep).is_ok());
        // self-referential list
        assert!(run(b"\x80\x02]q\x00h\x00a.").is_ok());
    }

    #[test]
    fn strided_gather_and_bounds() {
        let st = StorageRef {
            dtype: DType::F32,
            key: Rc::from("0"),
            numel: 6,
        };
        let data: Vec<f32> = (0..6).map(|x| x as f32).collect();
        // transpose of a 2x3 row-major matrix
        let t = TensorRef {
            storage: st.clone(),
            offset: 0,
            size: vec![3, 2],
            stride: vec![1, 3],
        };
        let n = check_tensor(&t, "t").unwrap();
        assert_eq!(gather(&data, &t, n), vec![0.0, 3.0, 1.0, 4.0, 2.0, 5.0]);
        let t = TensorRef {
            storage: st.clone(),
            offset: 2,
            size: vec![2],
            stride: vec![2],
        };
        assert_eq!(gather(&data, &t, 2), vec![2.0, 4.0]);
        let bad = TensorRef {
            storage: st.clone(),
            offset: 3,
            size: vec![2, 2],
            stride: vec![2, 1],
        };
        let e = check_tensor(&bad, "bad").unwrap_err().to_string();
        println!("{e}");
        assert!(e.contains("bad") && e.contains("storage with 6"));
        let huge = TensorRef {
            storage: st,
            offset: 0,
            size: vec![usize::MAX, 2],
            stride: vec![0, 0],
        };
        assert!(check_tensor(&huge, "huge").is_err());
    }

    #[test]
    fn half_conversion() {
        let f16_to_f32 = |h: u16| half::f16::from_bits(h).to_f32();
        assert_eq!(f16_to_f32(0x3c00), 1.0);
        assert_eq!(f16_to_f32(0xc000), -2.0);
        assert_eq!(f16_to_f32(0x0001), 2f32.powi(-24));
        assert_eq!(f16_to_f32(0x7bff), 65504.0);
        assert!(f16_to_f32(0x7e00).is_nan());
    }

    #[test]
    fn normalise_strips_prefix_and_detects_collisions() {
        let t = HostTensor::zeros(vec![1]);
        let sd: StateDict = [("module.a".to_string(), t.clone()), ("b".to_string(), t.clone())]
            .into_iter()
            .collect();
        let n = normalise_state_dict(sd).unwrap();
        assert_eq!(n.names().collect::<Vec<_>>(), vec!["a", "b"]);
        let sd: StateDict = [("module.a".to_string(), t.clone()), ("a".to_string(), t)].into_iter().collect();
        assert!(normalise_state_dict(sd).is_err());
    }
}
