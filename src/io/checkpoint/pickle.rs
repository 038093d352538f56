//! The pickle interpreter: a small stack machine that knows only the opcodes
//! `torch.save` writes and only the globals a state dict needs. Containers live in a flat
//! arena and are referred to by index, so hostile input can neither recurse nor balloon.

use std::collections::HashMap;
use std::rc::Rc;

/// Caps on interpreter state.
const MAX_STACK: usize = 1 << 22;
const MAX_MEMO: usize = 1 << 22;
const MAX_OBJECTS: usize = 1 << 22;
const MAX_CONTAINER_ITEMS: usize = 1 << 23;
/// Largest number of tensor dimensions accepted.
const MAX_NDIM: usize = 16;

// ---------------------------------------------------------------------------------------
// Pickle values

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(super) enum DType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
}

impl DType {
    pub(super) fn size(self) -> usize {
        match self {
            DType::F32 | DType::I32 => 4,
            DType::F64 | DType::I64 => 8,
            DType::F16 | DType::BF16 => 2,
        }
    }
    pub(super) fn is_float(self) -> bool {
        matches!(self, DType::F32 | DType::F64 | DType::F16 | DType::BF16)
    }
    pub(super) fn name(self) -> &'static str {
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
pub(super) enum Global {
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
pub(super) enum Value {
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
pub(super) enum Key {
    Str(Rc<str>),
    Int(i64),
}

#[derive(Debug, Default)]
pub(super) struct Dict {
    pub(super) items: Vec<(Value, Value)>,
    pub(super) index: HashMap<Key, usize>,
}

#[derive(Clone, Debug)]
pub(super) struct StorageRef {
    pub(super) dtype: DType,
    pub(super) key: Rc<str>,
    pub(super) numel: usize,
}

#[derive(Clone, Debug)]
pub(super) struct TensorRef {
    pub(super) storage: StorageRef,
    pub(super) offset: usize,
    pub(super) size: Vec<usize>,
    pub(super) stride: Vec<usize>,
}

#[derive(Debug)]
pub(super) enum Obj {
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Dict),
    Storage(StorageRef),
    Tensor(TensorRef),
}

// ---------------------------------------------------------------------------------------
// Interpreter

pub(super) struct Machine<'a> {
    code: &'a [u8],
    pos: usize,
    /// Offset of the opcode being executed (for error messages).
    pub(super) op_pos: usize,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: HashMap<u32, Value>,
    pub(super) arena: Vec<Obj>,
    items: usize,
}

pub(super) type PResult<T> = std::result::Result<T, String>;

impl<'a> Machine<'a> {
    pub(super) fn new(code: &'a [u8]) -> Self {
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

    /// The arena object `v` refers to, if it refers to one.
    pub(super) fn object(&self, v: &Value) -> Option<&Obj> {
        match v {
            Value::Obj(i) => self.arena.get(*i),
            _ => None,
        }
    }

    pub(super) fn kind(&self, v: &Value) -> &'static str {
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
        match self.object(v) {
            Some(Obj::Tuple(t)) | Some(Obj::List(t)) => Ok(t),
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
                let storage = match self.object(&args[0]) {
                    Some(Obj::Storage(s)) => s.clone(),
                    _ => {
                        return Err(format!(
                            "_rebuild_tensor_v2: first argument is a {}, not a storage",
                            self.kind(&args[0])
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

    pub(super) fn run(&mut self) -> PResult<Value> {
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
            Op::Stop => unreachable!("handled by run"),
            Op::Proto | Op::Frame | Op::Mark => self.step_control(op),
            Op::None
            | Op::NewTrue
            | Op::NewFalse
            | Op::BinUnicode
            | Op::ShortBinUnicode
            | Op::BinUnicode8
            | Op::ShortBinBytes
            | Op::BinBytes
            | Op::BinBytes8
            | Op::BinInt
            | Op::BinInt1
            | Op::BinInt2
            | Op::Long1
            | Op::BinFloat => self.step_scalar(op),
            Op::BinPut | Op::LongBinPut | Op::Memoize | Op::BinGet | Op::LongBinGet => self.step_memo(op),
            Op::EmptyDict | Op::EmptyList | Op::EmptyTuple | Op::Tuple1 | Op::Tuple2 | Op::Tuple3 | Op::Tuple | Op::List | Op::Dict => {
                self.step_new_container(op)
            }
            Op::SetItem | Op::SetItems | Op::Append | Op::Appends => self.step_fill(op),
            Op::Pop | Op::PopMark | Op::Dup => self.step_stack(op),
            _ => self.step_objects(op),
        }
    }

    /// PROTO, FRAME and MARK: opcodes that push no value.
    fn step_control(&mut self, op: Op) -> PResult<()> {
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
            Op::Mark => {
                if self.marks.len() >= MAX_STACK {
                    return Err("too many MARKs".into());
                }
                self.marks.push(self.stack.len());
            }
            other => unreachable!("{other:?} is not a control opcode"),
        }
        Ok(())
    }

    /// The opcodes that push one constant, string, bytes or number.
    fn step_scalar(&mut self, op: Op) -> PResult<()> {
        let v = match op {
            Op::None => Value::None,
            Op::NewTrue => Value::Bool(true),
            Op::NewFalse => Value::Bool(false),
            Op::BinUnicode | Op::ShortBinUnicode | Op::BinUnicode8 => {
                let n = self.length(op)?;
                self.string(n)?
            }
            Op::ShortBinBytes | Op::BinBytes | Op::BinBytes8 => {
                let n = usize::try_from(self.length(op)?).map_err(|_| "bytes length too large".to_string())?;
                Value::Bytes(Rc::from(self.take(n)?))
            }
            Op::BinInt => Value::Int(self.u32()? as i32 as i64),
            Op::BinInt1 => Value::Int(self.u8()? as i64),
            Op::BinInt2 => Value::Int(self.u16()? as i64),
            Op::Long1 => Value::Int(self.long1()?),
            Op::BinFloat => {
                let mut a = [0u8; 8];
                a.copy_from_slice(self.take(8)?);
                Value::Float(f64::from_be_bytes(a))
            }
            other => unreachable!("{other:?} is not a scalar opcode"),
        };
        self.push(v)
    }

    /// The memo opcodes: store the top of the stack, or push a stored value.
    fn step_memo(&mut self, op: Op) -> PResult<()> {
        match op {
            Op::BinPut | Op::LongBinPut | Op::Memoize => {
                let i = match op {
                    Op::BinPut => self.u8()? as u32,
                    Op::LongBinPut => self.u32()?,
                    _ => u32::try_from(self.memo.len()).map_err(|_| "memo too large".to_string())?,
                };
                self.memo_put(i)
            }
            Op::BinGet | Op::LongBinGet => {
                let i = if op == Op::BinGet { self.u8()? as u32 } else { self.u32()? };
                self.memo_get(i)
            }
            other => unreachable!("{other:?} is not a memo opcode"),
        }
    }

    /// The opcodes that make a new tuple, list or dict.
    fn step_new_container(&mut self, op: Op) -> PResult<()> {
        let v = match op {
            Op::EmptyDict => self.alloc(Obj::Dict(Dict::default()))?,
            Op::EmptyList => self.alloc(Obj::List(Vec::new()))?,
            Op::EmptyTuple => self.tuple(Vec::new())?,
            Op::Tuple1 | Op::Tuple2 | Op::Tuple3 => return self.tuple_n(op as usize - Op::Tuple1 as usize + 1),
            Op::Tuple => {
                let items = self.pop_mark()?;
                self.tuple(items)?
            }
            Op::List => {
                let items = self.pop_mark()?;
                self.count_items(items.len())?;
                self.alloc(Obj::List(items))?
            }
            Op::Dict => {
                let items = self.pop_mark()?;
                let v = self.alloc(Obj::Dict(Dict::default()))?;
                self.set_items(&v, items)?;
                v
            }
            other => unreachable!("{other:?} does not make a container"),
        };
        self.push(v)
    }

    /// SETITEM(S) and APPEND(S): values into the dict or list below them.
    fn step_fill(&mut self, op: Op) -> PResult<()> {
        match op {
            Op::SetItem => {
                let v = self.pop()?;
                let k = self.pop()?;
                let d = self.stack.last().cloned().ok_or("SETITEM without a dict")?;
                self.set_items(&d, vec![k, v])
            }
            Op::SetItems => {
                let kvs = self.pop_mark()?;
                let d = self.stack.last().cloned().ok_or("SETITEMS without a dict")?;
                self.set_items(&d, kvs)
            }
            Op::Append => {
                let v = self.pop()?;
                let l = self.stack.last().cloned().ok_or("APPEND without a list")?;
                self.append(&l, vec![v])
            }
            Op::Appends => {
                let vals = self.pop_mark()?;
                let l = self.stack.last().cloned().ok_or("APPENDS without a list")?;
                self.append(&l, vals)
            }
            other => unreachable!("{other:?} does not fill a container"),
        }
    }

    /// POP, POP_MARK and DUP.
    fn step_stack(&mut self, op: Op) -> PResult<()> {
        match op {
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
            other => unreachable!("{other:?} is not a stack opcode"),
        }
        Ok(())
    }

    /// The opcodes that name globals and build objects with them.
    fn step_objects(&mut self, op: Op) -> PResult<()> {
        match op {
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
}
