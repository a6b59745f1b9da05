//! A pickle reader that never executes anything: the opcodes of protocols 2–4 that
//! ScenarioNet / MetaDrive scenario files use, interpreted into plain data.
//!
//! Python's unpickler calls whatever callable a pickle names, which is why a pickle from an
//! untrusted source can run code. This reader has no callables: a `GLOBAL` / `STACK_GLOBAL`
//! resolves only the names in [`AllowedGlobal`] (numpy's array and dtype reconstruction, and
//! MetaDrive's `ScenarioDescription`, a `dict` subclass read as a dict), and every other name is
//! refused with [`PickleError::RefusedGlobal`]. `REDUCE` and `BUILD` only record their arguments
//! on the allowed objects; [`Pickle::array`] then reads the recorded numpy state as data.
//!
//! Objects live in an arena and values refer to them by index, so memoised objects shared by
//! several parents (numpy dtypes) and self-referential containers (older MetaDrive files have a
//! dict that contains itself) are represented exactly, without reference cycles in Rust.
//!
//! Opcodes outside the supported set (persistent ids, extension registry, `INST`/`OBJ`,
//! out-of-band buffers, ...) are errors that name the opcode and its offset.

use std::rc::Rc;

/// Largest number of objects (containers and reconstructed globals) one pickle may create.
const MAX_OBJECTS: usize = 50_000_000;
/// Deepest mark nesting accepted (protects the mark stack against hostile input).
const MAX_MARK_DEPTH: usize = 100_000;

/// A reader failure; the importer adds the file name.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum PickleError {
    /// The input ends before an opcode's arguments do (or a length argument exceeds the bytes
    /// left).
    #[error("pickle ends inside opcode {opcode:#04x} at byte {offset}")]
    Truncated {
        /// The opcode byte being read.
        opcode: u8,
        /// Byte offset of that opcode in the input.
        offset: usize,
    },
    /// The input ends between opcodes, before `STOP`.
    #[error("pickle ends without a STOP opcode")]
    NoStop,
    /// An opcode outside the supported set (see the module doc).
    #[error("unsupported pickle opcode {opcode:#04x} ({name}) at byte {offset}")]
    UnsupportedOpcode {
        /// The opcode byte.
        opcode: u8,
        /// Its name, for the message (`"unknown"` where this reader has none).
        name: &'static str,
        /// Byte offset of the opcode.
        offset: usize,
    },
    /// A `PROTO` opcode names a protocol other than 2–4.
    #[error("pickle protocol {0} is not supported (2 to 4 are)")]
    Protocol(u8),
    /// A `GLOBAL` / `STACK_GLOBAL` names something that is not an [`AllowedGlobal`]; this is
    /// how a pickle that would call code is rejected.
    #[error(
        "refused global {module}.{name} at byte {offset}: only numpy array/dtype reconstruction and MetaDrive's ScenarioDescription are resolved"
    )]
    RefusedGlobal {
        /// Python module of the refused name (`posix` for `os.system`).
        module: String,
        /// Attribute name within the module.
        name: String,
        /// Byte offset of the opcode.
        offset: usize,
    },
    /// The opcodes are individually valid but do not fit together (stack underflow, unset
    /// memo key, `APPEND` to a non-list, non-UTF-8 text, ...).
    #[error("malformed pickle at byte {offset}: {reason}")]
    Malformed {
        /// Byte offset of the offending opcode.
        offset: usize,
        /// What does not fit.
        reason: String,
    },
    /// The pickle would create more than `MAX_OBJECTS` (50 million) containers and globals.
    #[error("pickle creates more than {MAX_OBJECTS} objects")]
    TooLarge,
}

/// The globals this reader resolves. Nothing is called: each only tags the object that a
/// later `REDUCE` / `NEWOBJ` / `BUILD` fills with data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AllowedGlobal {
    /// `numpy.core.multiarray._reconstruct` (numpy 2: `numpy._core.multiarray`).
    Reconstruct,
    /// `numpy.ndarray`, the class argument of `_reconstruct`.
    NdarrayClass,
    /// `numpy.dtype`.
    Dtype,
    /// `metadrive.scenario.scenario_description.ScenarioDescription` (a `dict` subclass).
    ScenarioDescription,
}

impl AllowedGlobal {
    fn resolve(module: &str, name: &str) -> Option<Self> {
        match (module, name) {
            ("numpy.core.multiarray" | "numpy._core.multiarray", "_reconstruct") => Some(Self::Reconstruct),
            ("numpy", "ndarray") => Some(Self::NdarrayClass),
            ("numpy", "dtype") => Some(Self::Dtype),
            ("metadrive.scenario.scenario_description", "ScenarioDescription") => Some(Self::ScenarioDescription),
            _ => None,
        }
    }
}

/// Index of an object in [`Pickle::objects`].
pub type ObjId = usize;

/// A pickled value: scalars inline, containers by reference.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    /// Python `None`.
    None,
    /// Python `bool`.
    Bool(bool),
    /// Python `int`; integers that do not fit 64 bits are rejected.
    Int(i64),
    /// Python `float`.
    Float(f64),
    /// Python `str`; Python 2 byte strings (`SHORT_BINSTRING`, `BINSTRING`) are decoded as
    /// Latin-1.
    Str(Rc<str>),
    /// Python `bytes` (the raw buffer of a numpy array, for one).
    Bytes(Rc<[u8]>),
    /// A container or reconstructed global, by its index in [`Pickle::objects`]; two values
    /// with the same index are the same Python object.
    Obj(ObjId),
}

/// A container or a reconstructed global.
#[derive(Debug, Clone, PartialEq)]
pub enum Object {
    /// Python `list`.
    List(Vec<Value>),
    /// Python `tuple`.
    Tuple(Vec<Value>),
    /// Insertion-ordered entries (keys are compared by [`Pickle::get`]).
    Dict(Vec<(Value, Value)>),
    /// Python `set` or `frozenset`, in pickled order.
    Set(Vec<Value>),
    /// A resolved global itself (a class or function object, never called).
    Global(AllowedGlobal),
    /// `func(*args)` recorded, not called; `state` is what `BUILD` passed.
    Reduced {
        /// The reconstruction function or class: [`AllowedGlobal::Reconstruct`] or
        /// [`AllowedGlobal::Dtype`].
        func: AllowedGlobal,
        /// The argument tuple `REDUCE` would have called it with.
        args: Value,
        /// The `BUILD` state (`None` until a `BUILD` follows); for a numpy array, the tuple
        /// `(version, shape, dtype, is_fortran, raw bytes)`.
        state: Option<Value>,
    },
}

/// Element type of a numpy array this reader decodes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    /// `f8`: 64-bit float.
    F8,
    /// `f4`: 32-bit float.
    F4,
    /// `i8`: 64-bit signed integer.
    I8,
    /// `i4`: 32-bit signed integer.
    I4,
    /// `b1`: one-byte boolean (read as 0.0 / 1.0).
    Bool,
}

impl Dtype {
    fn size(self) -> usize {
        match self {
            Dtype::F8 | Dtype::I8 => 8,
            Dtype::F4 | Dtype::I4 => 4,
            Dtype::Bool => 1,
        }
    }
}

/// A numpy array read from a pickle: shape and values widened to `f64`, row-major.
#[derive(Debug, Clone, PartialEq)]
pub struct NdArray {
    /// Dimensions, outermost first; empty for a 0-d array.
    pub shape: Vec<usize>,
    /// Element type in the pickle (`F8` for arrays read from nested lists).
    pub dtype: Dtype,
    /// The elements in row-major (C) order, `shape.iter().product()` of them; Fortran-ordered
    /// 2-D arrays are transposed into this order.
    pub data: Vec<f64>,
}

impl NdArray {
    /// Number of rows (the first dimension; 1 for a scalar array).
    pub fn rows(&self) -> usize {
        self.shape.first().copied().unwrap_or(1)
    }

    /// Values per row (the product of the trailing dimensions).
    pub fn cols(&self) -> usize {
        self.shape.iter().skip(1).product::<usize>().max(if self.shape.len() > 1 { 0 } else { 1 })
    }

    /// Row `i` as a slice.
    pub fn row(&self, i: usize) -> &[f64] {
        let c = self.cols();
        &self.data[i * c..(i + 1) * c]
    }
}

/// A fully read pickle.
#[derive(Debug, Clone)]
pub struct Pickle {
    /// Arena of every container and reconstructed global, indexed by [`ObjId`].
    pub objects: Vec<Object>,
    /// The value `STOP` returned: the unpickled top-level object.
    pub root: Value,
}

/// Opcode names, for messages about unsupported ones.
fn opcode_name(op: u8) -> &'static str {
    match op {
        b'P' => "PERSID",
        b'Q' => "BINPERSID",
        b'i' => "INST",
        b'o' => "OBJ",
        0x82..=0x84 => "EXT",
        0x92 => "NEWOBJ_EX",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        b'I' => "INT",
        b'L' => "LONG",
        b'F' => "FLOAT",
        b'S' => "STRING",
        b'V' => "UNICODE",
        b'p' => "PUT",
        b'g' => "GET",
        b'l' => "LIST",
        b'd' => "DICT",
        b'R' | b'b' => "REDUCE/BUILD",
        _ => "unknown",
    }
}

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
    /// Offset and value of the opcode being read, for messages.
    op_at: usize,
    op: u8,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.data.len());
        match end {
            Some(end) => {
                let s = &self.data[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(PickleError::Truncated { opcode: self.op, offset: self.op_at }),
        }
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u16(&mut self) -> Result<u16, PickleError> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }

    fn u64(&mut self) -> Result<u64, PickleError> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }

    /// A length read as u64, checked against what is left of the input.
    fn len64(&mut self, n: u64) -> Result<usize, PickleError> {
        usize::try_from(n)
            .ok()
            .filter(|&n| n <= self.data.len() - self.pos)
            .ok_or(PickleError::Truncated { opcode: self.op, offset: self.op_at })
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.data[self.pos..];
        let nl = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or(PickleError::Truncated { opcode: self.op, offset: self.op_at })?;
        self.pos += nl + 1;
        std::str::from_utf8(&rest[..nl]).map_err(|_| self.malformed("a GLOBAL name is not UTF-8"))
    }

    fn malformed(&self, reason: impl Into<String>) -> PickleError {
        PickleError::Malformed { offset: self.op_at, reason: reason.into() }
    }
}

struct Machine {
    objects: Vec<Object>,
    stack: Vec<Value>,
    marks: Vec<usize>,
    memo: std::collections::HashMap<u32, Value>,
}

impl Machine {
    fn alloc(&mut self, o: Object) -> Result<Value, PickleError> {
        if self.objects.len() >= MAX_OBJECTS {
            return Err(PickleError::TooLarge);
        }
        self.objects.push(o);
        Ok(Value::Obj(self.objects.len() - 1))
    }

    fn pop(&mut self, r: &Reader) -> Result<Value, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return Err(r.malformed("stack underflow"));
        }
        self.stack.pop().ok_or_else(|| r.malformed("stack underflow"))
    }

    fn top(&self, r: &Reader) -> Result<&Value, PickleError> {
        self.stack.last().ok_or_else(|| r.malformed("empty stack"))
    }

    fn pop_mark(&mut self, r: &Reader) -> Result<Vec<Value>, PickleError> {
        let m = self.marks.pop().ok_or_else(|| r.malformed("no MARK on the stack"))?;
        if m > self.stack.len() {
            return Err(r.malformed("MARK above the stack top"));
        }
        Ok(self.stack.split_off(m))
    }

    fn pop_n(&mut self, n: usize, r: &Reader) -> Result<Vec<Value>, PickleError> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() < floor + n {
            return Err(r.malformed("stack underflow"));
        }
        Ok(self.stack.split_off(self.stack.len() - n))
    }

    fn object_mut(&mut self, v: &Value, r: &Reader) -> Result<&mut Object, PickleError> {
        match v {
            Value::Obj(id) => self.objects.get_mut(*id).ok_or_else(|| r.malformed("dangling object reference")),
            _ => Err(r.malformed("expected a container on the stack")),
        }
    }

    fn global(&mut self, module: &str, name: &str, r: &Reader) -> Result<Value, PickleError> {
        match AllowedGlobal::resolve(module, name) {
            Some(g) => self.alloc(Object::Global(g)),
            None => Err(PickleError::RefusedGlobal { module: module.into(), name: name.into(), offset: r.op_at }),
        }
    }

    fn global_of(&self, v: &Value) -> Option<AllowedGlobal> {
        match v {
            Value::Obj(id) => match self.objects.get(*id) {
                Some(Object::Global(g)) => Some(*g),
                _ => None,
            },
            _ => None,
        }
    }
}

/// Reads a pickle (protocol 2–4) into data, resolving only [`AllowedGlobal`]s.
pub fn read(data: &[u8]) -> Result<Pickle, PickleError> {
    let mut r = Reader { data, pos: 0, op_at: 0, op: 0 };
    let mut m = Machine { objects: Vec::new(), stack: Vec::new(), marks: Vec::new(), memo: Default::default() };
    loop {
        if r.pos >= data.len() {
            return Err(PickleError::NoStop);
        }
        r.op_at = r.pos;
        r.op = r.u8()?;
        if let Some(root) = m.step(&mut r)? {
            return Ok(Pickle { objects: m.objects, root });
        }
    }
}

impl Machine {
    /// Runs the opcode `r.op` (its arguments follow at `r.pos`); `Some(root)` at STOP.
    fn step(&mut self, r: &mut Reader) -> Result<Option<Value>, PickleError> {
        match r.op {
            0x80 | 0x95 | b'.' | b'(' | b'0' | b'1' | b'2' => return self.control(r),
            b'N' | 0x88 | 0x89 | b'J' | b'K' | b'M' | 0x8a | b'G' => {
                let v = scalar(r)?;
                self.stack.push(v);
            }
            0x8c | b'X' | 0x8d | b'U' | b'T' | b'C' | b'B' | 0x8e => {
                let v = text_or_bytes(r)?;
                self.stack.push(v);
            }
            b'}' | b']' | b')' | 0x8f | b't' | 0x85..=0x87 | 0x91 => self.new_container(r)?,
            b'a' | b'e' | 0x90 | b's' | b'u' => self.fill_container(r)?,
            b'q' | b'r' | 0x94 | b'h' | b'j' => self.memo_op(r)?,
            b'c' | 0x93 | b'R' | 0x81 | b'b' => self.object_op(r)?,
            op => return Err(PickleError::UnsupportedOpcode { opcode: op, name: opcode_name(op), offset: r.op_at }),
        }
        Ok(None)
    }

    /// PROTO, FRAME, STOP, MARK, POP, POP_MARK, DUP.
    fn control(&mut self, r: &mut Reader) -> Result<Option<Value>, PickleError> {
        match r.op {
            // PROTO
            0x80 => {
                let p = r.u8()?;
                if !(2..=4).contains(&p) {
                    return Err(PickleError::Protocol(p));
                }
            }
            // FRAME: an 8-byte length hint; the frame's opcodes follow inline.
            0x95 => {
                r.u64()?;
            }
            // STOP
            b'.' => return self.pop(r).map(Some),
            // MARK
            b'(' => {
                if self.marks.len() >= MAX_MARK_DEPTH {
                    return Err(r.malformed("MARKs nested too deeply"));
                }
                self.marks.push(self.stack.len());
            }
            b'0' => {
                self.pop(r)?;
            }
            b'1' => {
                self.pop_mark(r)?;
            }
            _ => {
                let v = self.top(r)?.clone();
                self.stack.push(v);
            }
        }
        Ok(None)
    }

    /// Empty containers, and tuples and frozensets built from the stack.
    fn new_container(&mut self, r: &mut Reader) -> Result<(), PickleError> {
        let object = match r.op {
            b'}' => Object::Dict(vec![]),
            b']' => Object::List(vec![]),
            b')' => Object::Tuple(vec![]),
            0x8f => Object::Set(vec![]),
            b't' => Object::Tuple(self.pop_mark(r)?),
            // FROZENSET
            0x91 => Object::Set(self.pop_mark(r)?),
            // TUPLE1..TUPLE3
            _ => {
                let n = (r.op - 0x84) as usize;
                Object::Tuple(self.pop_n(n, r)?)
            }
        };
        let v = self.alloc(object)?;
        self.stack.push(v);
        Ok(())
    }

    /// APPEND, APPENDS, ADDITEMS, SETITEM, SETITEMS: into the container under the items.
    fn fill_container(&mut self, r: &mut Reader) -> Result<(), PickleError> {
        match r.op {
            b'a' => {
                let item = self.pop(r)?;
                let target = self.top(r)?.clone();
                match self.object_mut(&target, r)? {
                    Object::List(l) => l.push(item),
                    _ => return Err(r.malformed("APPEND to a non-list")),
                }
            }
            b'e' | 0x90 => {
                let items = self.pop_mark(r)?;
                let target = self.top(r)?.clone();
                match (r.op, self.object_mut(&target, r)?) {
                    (b'e', Object::List(l)) => l.extend(items),
                    (0x90, Object::Set(s)) => s.extend(items),
                    _ => return Err(r.malformed("APPENDS/ADDITEMS to the wrong container")),
                }
            }
            _ => {
                let items = if r.op == b's' { self.pop_n(2, r)? } else { self.pop_mark(r)? };
                if items.len() % 2 != 0 {
                    return Err(r.malformed("SETITEMS with an odd number of items"));
                }
                let target = self.top(r)?.clone();
                let Object::Dict(d) = self.object_mut(&target, r)? else {
                    return Err(r.malformed("SETITEM(S) on a non-dict"));
                };
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    match d.iter_mut().find(|(key, _)| *key == k) {
                        Some(entry) => entry.1 = v,
                        None => d.push((k, v)),
                    }
                }
            }
        }
        Ok(())
    }

    /// The memo: BINPUT, LONG_BINPUT, MEMOIZE; BINGET, LONG_BINGET.
    fn memo_op(&mut self, r: &mut Reader) -> Result<(), PickleError> {
        match r.op {
            b'q' | b'r' | 0x94 => {
                let key = match r.op {
                    b'q' => r.u8()? as u32,
                    b'r' => r.u32()?,
                    _ => self.memo.len() as u32,
                };
                let v = self.top(r)?.clone();
                self.memo.insert(key, v);
            }
            _ => {
                let key = if r.op == b'h' { r.u8()? as u32 } else { r.u32()? };
                let v =
                    self.memo.get(&key).cloned().ok_or_else(|| r.malformed(format!("memo key {key} is not set")))?;
                self.stack.push(v);
            }
        }
        Ok(())
    }

    /// GLOBAL, STACK_GLOBAL, REDUCE, NEWOBJ, BUILD: only on the allowed globals, and only
    /// recorded, never called.
    fn object_op(&mut self, r: &mut Reader) -> Result<(), PickleError> {
        let v = match r.op {
            // GLOBAL (text)
            b'c' => {
                let module = r.line()?.to_string();
                let name = r.line()?.to_string();
                self.global(&module, &name, r)?
            }
            // STACK_GLOBAL
            0x93 => {
                let parts = self.pop_n(2, r)?;
                let (Value::Str(module), Value::Str(name)) = (&parts[0], &parts[1]) else {
                    return Err(r.malformed("STACK_GLOBAL needs two strings"));
                };
                self.global(module, name, r)?
            }
            // REDUCE: records `func(args)` for the allowed reconstruction functions.
            b'R' => {
                let parts = self.pop_n(2, r)?;
                let func = self.global_of(&parts[0]).ok_or_else(|| r.malformed("REDUCE of something not a global"))?;
                match func {
                    AllowedGlobal::Reconstruct | AllowedGlobal::Dtype => {}
                    other => return Err(r.malformed(format!("REDUCE of {other:?} is not supported"))),
                }
                self.alloc(Object::Reduced { func, args: parts[1].clone(), state: None })?
            }
            // NEWOBJ: `cls.__new__(cls, *args)`; only ScenarioDescription (an empty dict).
            0x81 => {
                let parts = self.pop_n(2, r)?;
                match self.global_of(&parts[0]) {
                    Some(AllowedGlobal::ScenarioDescription) => self.alloc(Object::Dict(vec![]))?,
                    _ => return Err(r.malformed("NEWOBJ of a class other than ScenarioDescription")),
                }
            }
            // BUILD: `__setstate__`, recorded on a reduced object; nothing new on the stack.
            _ => {
                let state = self.pop(r)?;
                let target = self.top(r)?.clone();
                return match self.object_mut(&target, r)? {
                    Object::Reduced { state: s @ None, .. } => {
                        *s = Some(state);
                        Ok(())
                    }
                    _ => Err(r.malformed("BUILD on an object that is not a numpy array or dtype")),
                };
            }
        };
        self.stack.push(v);
        Ok(())
    }
}

/// None, booleans, integers (BININT, BININT1, BININT2, LONG1) and BINFLOAT.
fn scalar(r: &mut Reader) -> Result<Value, PickleError> {
    Ok(match r.op {
        b'N' => Value::None,
        0x88 => Value::Bool(true),
        0x89 => Value::Bool(false),
        b'J' => Value::Int(r.u32()? as i32 as i64),
        b'K' => Value::Int(r.u8()? as i64),
        b'M' => Value::Int(r.u16()? as i64),
        // LONG1: little-endian two's complement, at most 8 bytes here.
        0x8a => {
            let n = r.u8()? as usize;
            let b = r.take(n)?;
            if n > 8 {
                return Err(r.malformed(format!("LONG1 of {n} bytes does not fit 64 bits")));
            }
            let mut a = [0u8; 8];
            a[..n].copy_from_slice(b);
            if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                a[n..].fill(0xff);
            }
            Value::Int(i64::from_le_bytes(a))
        }
        _ => {
            let b = r.take(8)?;
            let mut a = [0u8; 8];
            a.copy_from_slice(b);
            Value::Float(f64::from_be_bytes(a))
        }
    })
}

/// Strings (SHORT_BINUNICODE, BINUNICODE, BINUNICODE8; SHORT_BINSTRING, BINSTRING) and bytes
/// (SHORT_BINBYTES, BINBYTES, BINBYTES8).
fn text_or_bytes(r: &mut Reader) -> Result<Value, PickleError> {
    let n = match r.op {
        0x8c | b'U' | b'C' => r.u8()? as usize,
        b'X' | b'T' | b'B' => r.u32()? as usize,
        _ => {
            let n = r.u64()?;
            r.len64(n)?
        }
    };
    let b = r.take(n)?;
    Ok(match r.op {
        b'C' | b'B' | 0x8e => Value::Bytes(Rc::from(b)),
        // Protocol-2 byte strings are Latin-1 (what Python 3 decodes them as by default).
        b'U' | b'T' => Value::Str(Rc::from(b.iter().map(|&c| c as char).collect::<String>().as_str())),
        _ => Value::Str(Rc::from(
            std::str::from_utf8(b).map_err(|_| r.malformed("string is not UTF-8"))?.to_string().as_str(),
        )),
    })
}

/// Why a value does not have the expected shape; the importer says where.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct ShapeError(pub String);

impl Pickle {
    fn object(&self, v: &Value) -> Option<&Object> {
        match v {
            Value::Obj(id) => self.objects.get(*id),
            _ => None,
        }
    }

    /// Entries of a dict value.
    pub fn dict<'p>(&'p self, v: &Value) -> Option<&'p [(Value, Value)]> {
        match self.object(v)? {
            Object::Dict(d) => Some(d),
            _ => None,
        }
    }

    /// Items of a list or tuple value.
    pub fn seq<'p>(&'p self, v: &Value) -> Option<&'p [Value]> {
        match self.object(v)? {
            Object::List(l) | Object::Tuple(l) => Some(l),
            _ => None,
        }
    }

    /// The value under string key `key` of a dict value.
    pub fn get<'p>(&'p self, v: &Value, key: &str) -> Option<&'p Value> {
        self.dict(v)?.iter().find(|(k, _)| matches!(k, Value::Str(s) if &**s == key)).map(|(_, v)| v)
    }

    /// A string value.
    pub fn str<'p>(&self, v: &'p Value) -> Option<&'p str> {
        match v {
            Value::Str(s) => Some(s),
            _ => None,
        }
    }

    /// A number: int, float or bool, or a string holding one (some MetaDrive files store lane
    /// indices as strings).
    pub fn number(&self, v: &Value) -> Option<f64> {
        match v {
            Value::Int(i) => Some(*i as f64),
            Value::Float(f) => Some(*f),
            Value::Bool(b) => Some(*b as u8 as f64),
            Value::Str(s) => s.trim().parse().ok(),
            _ => None,
        }
    }

    /// A key or id as text: strings as they are, integers in decimal.
    pub fn key_text(&self, v: &Value) -> Option<String> {
        match v {
            Value::Str(s) => Some(s.to_string()),
            Value::Int(i) => Some(i.to_string()),
            _ => None,
        }
    }

    /// A numpy array (`_reconstruct` + `BUILD` state), or a list of numbers / of equal-length
    /// number lists (some files store polylines as lists), as an [`NdArray`] of `f64`.
    pub fn array(&self, v: &Value) -> Result<NdArray, ShapeError> {
        match self.object(v) {
            Some(Object::Reduced { func: AllowedGlobal::Reconstruct, state, .. }) => {
                let state = state.as_ref().ok_or_else(|| ShapeError("numpy array without state".into()))?;
                self.array_from_state(state)
            }
            Some(Object::List(items)) | Some(Object::Tuple(items)) => self.array_from_lists(items),
            _ => Err(ShapeError("expected a numpy array or a list of numbers".into())),
        }
    }

    fn array_from_lists(&self, items: &[Value]) -> Result<NdArray, ShapeError> {
        let mut data = Vec::new();
        let mut cols: Option<usize> = None;
        for it in items {
            let row: Vec<f64> = match self.seq(it) {
                Some(inner) => inner
                    .iter()
                    .map(|x| self.number(x).ok_or_else(|| ShapeError("non-numeric list element".into())))
                    .collect::<Result<_, _>>()?,
                None => vec![self.number(it).ok_or_else(|| ShapeError("non-numeric list element".into()))?],
            };
            match cols {
                None => cols = Some(row.len()),
                Some(c) if c != row.len() => return Err(ShapeError("ragged nested list".into())),
                _ => {}
            }
            data.extend(row);
        }
        let c = cols.unwrap_or(1);
        let shape = if items.first().is_some_and(|it| self.seq(it).is_some()) {
            vec![items.len(), c]
        } else {
            vec![items.len()]
        };
        Ok(NdArray { shape, dtype: Dtype::F8, data })
    }

    fn array_from_state(&self, state: &Value) -> Result<NdArray, ShapeError> {
        let parts = self.seq(state).ok_or_else(|| ShapeError("numpy state is not a tuple".into()))?;
        // (version, shape, dtype, is_fortran, raw data)
        if parts.len() != 5 {
            return Err(ShapeError(format!("numpy state has {} fields, not 5", parts.len())));
        }
        let shape: Vec<usize> = self
            .seq(&parts[1])
            .ok_or_else(|| ShapeError("numpy shape is not a tuple".into()))?
            .iter()
            .map(|d| match d {
                Value::Int(n) if *n >= 0 => Ok(*n as usize),
                _ => Err(ShapeError("numpy shape holds a non-integer".into())),
            })
            .collect::<Result<_, _>>()?;
        let (dtype, big_endian) = self.dtype(&parts[2])?;
        let fortran = matches!(parts[3], Value::Bool(true));
        let Value::Bytes(raw) = &parts[4] else {
            return Err(ShapeError("numpy data is not raw bytes (object arrays are not supported)".into()));
        };
        let count = shape
            .iter()
            .try_fold(1usize, |a, &d| a.checked_mul(d))
            .ok_or_else(|| ShapeError("numpy shape overflows".into()))?;
        let need = count.checked_mul(dtype.size()).ok_or_else(|| ShapeError("numpy shape overflows".into()))?;
        if raw.len() != need {
            return Err(ShapeError(format!("numpy data has {} bytes, shape {shape:?} needs {need}", raw.len())));
        }
        let mut data: Vec<f64> = raw
            .chunks_exact(dtype.size())
            .map(|c| {
                let mut b = [0u8; 8];
                b[..c.len()].copy_from_slice(c);
                if big_endian {
                    b[..c.len()].reverse();
                }
                match dtype {
                    Dtype::F8 => f64::from_le_bytes(b),
                    Dtype::F4 => f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Dtype::I8 => i64::from_le_bytes(b) as f64,
                    Dtype::I4 => i32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64,
                    Dtype::Bool => (b[0] != 0) as u8 as f64,
                }
            })
            .collect();
        if fortran && shape.len() == 2 {
            let (r, c) = (shape[0], shape[1]);
            data = (0..r * c).map(|k| data[(k % c) * r + k / c]).collect();
        } else if fortran && shape.len() > 2 {
            return Err(ShapeError("Fortran-ordered arrays of more than 2 dimensions are not supported".into()));
        }
        Ok(NdArray { shape, dtype, data })
    }

    /// `(element type, big-endian)` of a reconstructed `numpy.dtype`.
    fn dtype(&self, v: &Value) -> Result<(Dtype, bool), ShapeError> {
        let Some(Object::Reduced { func: AllowedGlobal::Dtype, args, state }) = self.object(v) else {
            return Err(ShapeError("numpy dtype expected".into()));
        };
        let code = self.seq(args).and_then(|a| a.first()).and_then(|c| self.str(c)).unwrap_or("");
        let dtype = match code {
            "f8" => Dtype::F8,
            "f4" => Dtype::F4,
            "i8" => Dtype::I8,
            "i4" => Dtype::I4,
            "b1" => Dtype::Bool,
            other => return Err(ShapeError(format!("numpy dtype {other:?} is not supported"))),
        };
        // dtype state: (version, byte order, ...); '<' little, '>' big, '|' / '=' not swapped.
        let order = state.as_ref().and_then(|s| self.seq(s)).and_then(|s| s.get(1)).and_then(|o| self.str(o));
        Ok((dtype, order == Some(">")))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `pickle.dumps({'a': [1, 2.5, 'x'], 'b': (True, None)}, protocol=4)`.
    const SIMPLE: &[u8] = b"\x80\x04\x95$\x00\x00\x00\x00\x00\x00\x00}\x94(\x8c\x01a\x94]\x94(K\x01G@\x04\x00\x00\x00\x00\x00\x00\x8c\x01x\x94e\x8c\x01b\x94\x88N\x86\x94u.";

    #[test]
    fn reads_plain_containers() {
        let p = read(SIMPLE).unwrap();
        let a = p.get(&p.root, "a").unwrap();
        let items = p.seq(a).unwrap();
        assert_eq!(items.len(), 3);
        assert_eq!(items[0], Value::Int(1));
        assert_eq!(items[1], Value::Float(2.5));
        assert_eq!(p.str(&items[2]), Some("x"));
        let b = p.seq(p.get(&p.root, "b").unwrap()).unwrap();
        assert_eq!(b, &[Value::Bool(true), Value::None]);
    }

    /// `pickle.dumps(np.array([[1.0, 2.0], [3.0, 4.0]]), protocol=4)` (numpy 1.x).
    const ARRAY: &[u8] = b"\x80\x04\x95\xaa\x00\x00\x00\x00\x00\x00\x00\x8c\x15numpy.core.multiarray\x94\x8c\x0c_reconstruct\x94\x93\x94\x8c\x05numpy\x94\x8c\x07ndarray\x94\x93\x94K\x00\x85\x94C\x01b\x94\x87\x94R\x94(K\x01K\x02K\x02\x86\x94h\x03\x8c\x05dtype\x94\x93\x94\x8c\x02f8\x94\x89\x88\x87\x94R\x94(K\x03\x8c\x01<\x94NNNJ\xff\xff\xff\xffJ\xff\xff\xff\xffK\x00t\x94b\x89C \x00\x00\x00\x00\x00\x00\xf0?\x00\x00\x00\x00\x00\x00\x00@\x00\x00\x00\x00\x00\x00\x08@\x00\x00\x00\x00\x00\x00\x10@\x94t\x94b.";

    #[test]
    fn reads_a_numpy_array_as_data() {
        let p = read(ARRAY).unwrap();
        let a = p.array(&p.root).unwrap();
        assert_eq!(a.shape, vec![2, 2]);
        assert_eq!(a.dtype, Dtype::F8);
        assert_eq!(a.data, vec![1.0, 2.0, 3.0, 4.0]);
        assert_eq!(a.row(1), &[3.0, 4.0]);
    }

    /// `pickle.dumps(os.system, protocol=4)` followed by a call: `os.system('echo pwned')`.
    const CALLS_A_FUNCTION: &[u8] = b"\x80\x04\x95%\x00\x00\x00\x00\x00\x00\x00\x8c\x05posix\x94\x8c\x06system\x94\x93\x94\x8c\x0aecho pwned\x94\x85\x94R\x94.";
    /// The same at protocol 0 (a text `GLOBAL` opcode).
    const CALLS_A_FUNCTION_TEXT: &[u8] = b"cposix\x0asystem\x0ap0\x0a(Vecho pwned\x0ap1\x0atp2\x0aRp3\x0a.";

    #[test]
    fn refuses_a_pickle_that_would_call_a_function() {
        match read(CALLS_A_FUNCTION) {
            Err(PickleError::RefusedGlobal { module, name, .. }) => {
                assert_eq!((module.as_str(), name.as_str()), ("posix", "system"))
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
        match read(CALLS_A_FUNCTION_TEXT) {
            Err(PickleError::RefusedGlobal { module, name, .. }) => {
                assert_eq!((module.as_str(), name.as_str()), ("posix", "system"))
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
    }

    #[test]
    fn every_truncation_is_an_error() {
        for cut in 0..ARRAY.len() {
            assert!(read(&ARRAY[..cut]).is_err(), "cut at {cut} was accepted");
        }
    }

    #[test]
    fn self_referential_dict_is_represented() {
        // d = {}; d['self'] = d; pickle.dumps(d, protocol=4)
        let data = b"\x80\x04\x95\x0d\x00\x00\x00\x00\x00\x00\x00}\x94\x8c\x04self\x94h\x00s.";
        let p = read(data).unwrap();
        let inner = p.get(&p.root, "self").unwrap();
        assert_eq!(inner, &p.root);
    }
}
