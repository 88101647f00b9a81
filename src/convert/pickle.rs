//! A restricted pickle reader for PyTorch checkpoints.
//!
//! It decodes every opcode of protocols 0–5 into a value graph held in an arena, and **never
//! imports or calls anything**: `GLOBAL`/`STACK_GLOBAL` only push a reference `(module, name)`,
//! and `REDUCE`/`NEWOBJ`/`OBJ`/`INST`/`BUILD` are interpreted for the handful of globals a
//! state_dict needs (`collections.OrderedDict`, `torch._utils._rebuild_tensor_v2`,
//! `torch._utils._rebuild_parameter`, `torch.*Storage` through persistent ids). Any other global
//! produces an opaque [`Value::Unsupported`] node naming it, so that optimizer state, trainer
//! metadata or numpy scalars elsewhere in a checkpoint are skipped without being built; the
//! caller reports an error only when such a node sits where a tensor must be read.
//!
//! Values live in an arena (`Vec<Value>`) and refer to each other by index, so shared and even
//! cyclic references (through the memo) cost nothing and dropping the graph never recurses.
//! Strings are reference-counted (`Arc<str>`): `STACK_GLOBAL`, `persistent_load` and the
//! names of unsupported objects share them instead of copying.
//! All lengths are checked against the remaining input before anything is allocated.
//!
//! **Memory budget.** Every byte the reader allocates (arena nodes, strings, container items,
//! stack and memo entries, and the copies a supported constructor makes, e.g. `OrderedDict(list)`)
//! is charged against a budget of [`BUDGET_PER_BYTE`] × the pickle's size + [`BUDGET_FLOOR`]
//! (i.e. 32 bytes per input byte plus 256 MiB). A pickle that needs more — the signature of an
//! amplification attack, a real state_dict pickle needs 2–6 bytes per input byte — is refused
//! with a clear error instead of exhausting the machine's memory.

use std::cell::Cell;
use std::collections::HashMap;
use std::sync::Arc;

use crate::tensorio::dtype::DType;

/// Index of a value in [`Pickle::nodes`].
pub type Id = usize;

/// A reference to a storage: the persistent id `('storage', torch.XStorage, key, location, numel)`.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StorageRef {
    pub dtype: DType,
    /// The archive entry `<top>/data/<key>`.
    pub key: String,
    pub location: String,
    /// Number of elements the storage declares.
    pub numel: u64,
}

/// A tensor as `_rebuild_tensor_v2` describes it: a strided view of a storage (in elements).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct TensorRef {
    pub storage: StorageRef,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

impl TensorRef {
    pub fn dtype(&self) -> DType {
        self.storage.dtype
    }

    /// Number of elements, `None` on overflow.
    pub fn numel(&self) -> Option<u64> {
        self.shape.iter().try_fold(1u64, |a, &d| a.checked_mul(d))
    }

    /// Whether the view is the row-major layout of `shape` (strides of size-1 dims do not matter).
    pub fn is_contiguous(&self) -> bool {
        let mut expect = 1u64;
        for (&d, &s) in self.shape.iter().zip(&self.stride).rev() {
            if d != 1 && s != expect {
                return false;
            }
            expect = expect.saturating_mul(d);
        }
        true
    }

    /// One past the largest storage element the view touches (`offset` for an empty tensor),
    /// `None` on overflow.
    pub fn storage_end(&self) -> Option<u64> {
        if self.shape.contains(&0) {
            return Some(self.offset);
        }
        let mut last = self.offset;
        for (&d, &s) in self.shape.iter().zip(&self.stride) {
            last = last.checked_add((d - 1).checked_mul(s)?)?;
        }
        last.checked_add(1)
    }
}

/// One node of the value graph.
#[derive(Debug, Clone, PartialEq)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    /// An integer outside the i64 range (its value is not kept).
    BigInt,
    Float(f64),
    Str(Arc<str>),
    Bytes(Vec<u8>),
    Tuple(Vec<Id>),
    List(Vec<Id>),
    /// Insertion-ordered items; a later item with an equal key replaces an earlier one
    /// (see [`Pickle::dict_items`]).
    Dict(Vec<(Id, Id)>),
    Set(Vec<Id>),
    /// A reference to a global pushed by `GLOBAL`/`STACK_GLOBAL`; never resolved.
    Global {
        module: Arc<str>,
        name: Arc<str>,
    },
    Storage(Box<StorageRef>),
    Tensor(Box<TensorRef>),
    /// An object that would be built by calling or instantiating a global this reader does not
    /// support (e.g. `numpy.core.multiarray.scalar`, `os.system`); nothing was built.
    Unsupported(Arc<str>),
    /// A supported constructor called with arguments it cannot accept.
    Invalid(String),
}

impl Value {
    /// A short description for error messages.
    pub fn kind(&self) -> String {
        match self {
            Value::None => "None".into(),
            Value::Bool(_) => "a bool".into(),
            Value::Int(_) | Value::BigInt => "an int".into(),
            Value::Float(_) => "a float".into(),
            Value::Str(_) => "a string".into(),
            Value::Bytes(_) => "bytes".into(),
            Value::Tuple(_) => "a tuple".into(),
            Value::List(_) => "a list".into(),
            Value::Dict(_) => "a dict".into(),
            Value::Set(_) => "a set".into(),
            Value::Global { module, name } => {
                format!("a reference to the global `{module}.{name}`")
            }
            Value::Storage(_) => "a bare storage".into(),
            Value::Tensor(_) => "a tensor".into(),
            Value::Unsupported(g) => {
                format!("an object built by the unsupported global `{g}` (not read)")
            }
            Value::Invalid(m) => format!("an invalid object ({m})"),
        }
    }
}

/// A decoded pickle: the arena and the root object.
#[derive(Debug, Clone)]
pub struct Pickle {
    pub nodes: Vec<Value>,
    pub root: Id,
    /// The protocol announced by `PROTO` (0 when absent).
    pub protocol: u8,
}

/// A malformed pickle: the problem and the byte offset where it was found.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickleError {
    pub offset: usize,
    pub msg: String,
}

impl std::fmt::Display for PickleError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "malformed pickle at byte {}: {}", self.offset, self.msg)
    }
}

impl std::error::Error for PickleError {}

impl Pickle {
    pub fn get(&self, id: Id) -> &Value {
        &self.nodes[id]
    }

    /// The items of a dict node with string keys, later duplicates replacing earlier values
    /// (at the position of the first occurrence). Items whose key is not a string are returned
    /// in `non_str` (their count). `None` if `id` is not a dict.
    pub fn dict_items(&self, id: Id) -> Option<(Vec<(String, Id)>, usize)> {
        let Value::Dict(items) = self.get(id) else {
            return None;
        };
        let mut out: Vec<(String, Id)> = Vec::with_capacity(items.len());
        let mut pos: HashMap<&str, usize> = HashMap::with_capacity(items.len());
        let mut non_str = 0;
        for &(k, v) in items {
            match self.get(k) {
                Value::Str(s) => {
                    if let Some(&i) = pos.get(&**s) {
                        out[i].1 = v;
                    } else {
                        pos.insert(s, out.len());
                        out.push((s.to_string(), v));
                    }
                }
                _ => non_str += 1,
            }
        }
        Some((out, non_str))
    }

    /// The value under string key `key` of dict `id` (last occurrence wins).
    pub fn dict_get(&self, id: Id, key: &str) -> Option<Id> {
        let Value::Dict(items) = self.get(id) else {
            return None;
        };
        items
            .iter()
            .rev()
            .find(|(k, _)| matches!(self.get(*k), Value::Str(s) if &**s == key))
            .map(|&(_, v)| v)
    }
}

/// Most values one pickle may create (a real state_dict pickle has a few hundred thousand).
pub const MAX_NODES: usize = 8 << 20;
/// Largest memo index accepted from text `PUT`/`GET` opcodes.
const MAX_TEXT_MEMO: u64 = u32::MAX as u64;
/// Largest number of dimensions of a tensor.
pub const MAX_DIMS: usize = 64;
/// Memory budget of one parse, per byte of pickle (see the module docs).
pub const BUDGET_PER_BYTE: u64 = 32;
/// Memory budget of one parse on top of the per-byte part.
pub const BUDGET_FLOOR: u64 = 256 << 20;

/// The memory budget of parsing a pickle of `len` bytes.
pub fn budget_for(len: usize) -> u64 {
    (len as u64)
        .saturating_mul(BUDGET_PER_BYTE)
        .saturating_add(BUDGET_FLOOR)
}

const NODE_BYTES: u64 = std::mem::size_of::<Value>() as u64;
const ID_BYTES: u64 = std::mem::size_of::<Id>() as u64;
/// A memo entry (hash map slot with its share of the table's slack).
const MEMO_BYTES: u64 = 48;

mod op {
    pub const MARK: u8 = b'(';
    pub const STOP: u8 = b'.';
    pub const POP: u8 = b'0';
    pub const POP_MARK: u8 = b'1';
    pub const DUP: u8 = b'2';
    pub const FLOAT: u8 = b'F';
    pub const INT: u8 = b'I';
    pub const BININT: u8 = b'J';
    pub const BININT1: u8 = b'K';
    pub const LONG: u8 = b'L';
    pub const BININT2: u8 = b'M';
    pub const NONE: u8 = b'N';
    pub const PERSID: u8 = b'P';
    pub const BINPERSID: u8 = b'Q';
    pub const REDUCE: u8 = b'R';
    pub const STRING: u8 = b'S';
    pub const BINSTRING: u8 = b'T';
    pub const SHORT_BINSTRING: u8 = b'U';
    pub const UNICODE: u8 = b'V';
    pub const BINUNICODE: u8 = b'X';
    pub const APPEND: u8 = b'a';
    pub const BUILD: u8 = b'b';
    pub const GLOBAL: u8 = b'c';
    pub const DICT: u8 = b'd';
    pub const EMPTY_DICT: u8 = b'}';
    pub const APPENDS: u8 = b'e';
    pub const GET: u8 = b'g';
    pub const BINGET: u8 = b'h';
    pub const INST: u8 = b'i';
    pub const LONG_BINGET: u8 = b'j';
    pub const LIST: u8 = b'l';
    pub const EMPTY_LIST: u8 = b']';
    pub const OBJ: u8 = b'o';
    pub const PUT: u8 = b'p';
    pub const BINPUT: u8 = b'q';
    pub const LONG_BINPUT: u8 = b'r';
    pub const SETITEM: u8 = b's';
    pub const TUPLE: u8 = b't';
    pub const EMPTY_TUPLE: u8 = b')';
    pub const SETITEMS: u8 = b'u';
    pub const BINFLOAT: u8 = b'G';
    pub const PROTO: u8 = 0x80;
    pub const NEWOBJ: u8 = 0x81;
    pub const EXT1: u8 = 0x82;
    pub const EXT2: u8 = 0x83;
    pub const EXT4: u8 = 0x84;
    pub const TUPLE1: u8 = 0x85;
    pub const TUPLE2: u8 = 0x86;
    pub const TUPLE3: u8 = 0x87;
    pub const NEWTRUE: u8 = 0x88;
    pub const NEWFALSE: u8 = 0x89;
    pub const LONG1: u8 = 0x8a;
    pub const LONG4: u8 = 0x8b;
    pub const BINBYTES: u8 = b'B';
    pub const SHORT_BINBYTES: u8 = b'C';
    pub const SHORT_BINUNICODE: u8 = 0x8c;
    pub const BINUNICODE8: u8 = 0x8d;
    pub const BINBYTES8: u8 = 0x8e;
    pub const EMPTY_SET: u8 = 0x8f;
    pub const ADDITEMS: u8 = 0x90;
    pub const FROZENSET: u8 = 0x91;
    pub const NEWOBJ_EX: u8 = 0x92;
    pub const STACK_GLOBAL: u8 = 0x93;
    pub const MEMOIZE: u8 = 0x94;
    pub const FRAME: u8 = 0x95;
    pub const BYTEARRAY8: u8 = 0x96;
    pub const NEXT_BUFFER: u8 = 0x97;
    pub const READONLY_BUFFER: u8 = 0x98;
}

/// Decodes a pickle. Never executes anything; see the module docs.
pub fn parse(data: &[u8]) -> Result<Pickle, PickleError> {
    parse_with_budget(data, budget_for(data.len()))
}

/// [`parse`] with an explicit memory budget in bytes.
pub fn parse_with_budget(data: &[u8], budget: u64) -> Result<Pickle, PickleError> {
    Unpickler {
        budget: Cell::new(budget),
        limit: budget,
        data,
        pos: 0,
        op_pos: 0,
        nodes: Vec::new(),
        stack: Vec::new(),
        marks: Vec::new(),
        memo: HashMap::new(),
        protocol: 0,
    }
    .run()
}

struct Unpickler<'a> {
    /// Bytes of the budget left, and the whole budget (for the message).
    budget: Cell<u64>,
    limit: u64,
    data: &'a [u8],
    pos: usize,
    op_pos: usize,
    nodes: Vec<Value>,
    stack: Vec<Id>,
    marks: Vec<usize>,
    memo: HashMap<u64, Id>,
    protocol: u8,
}

type R<T> = Result<T, PickleError>;

impl<'a> Unpickler<'a> {
    fn err<T>(&self, msg: impl Into<String>) -> R<T> {
        Err(PickleError {
            offset: self.op_pos,
            msg: msg.into(),
        })
    }

    /// Charges `bytes` against the memory budget.
    fn charge(&self, bytes: u64) -> R<()> {
        match self.budget.get().checked_sub(bytes) {
            Some(left) => {
                self.budget.set(left);
                Ok(())
            }
            None => {
                self.budget.set(0);
                self.err(format!(
                "decoding needs more than {} MiB of memory (budget: {BUDGET_PER_BYTE} bytes per \
                 pickle byte + {} MiB): refusing an amplifying pickle",
                self.limit >> 20,
                BUDGET_FLOOR >> 20
            ))
            }
        }
    }

    /// [`Self::charge`] for code that builds a [`Value`] and reports problems inside it.
    fn charge_or_invalid(&self, bytes: u64) -> Option<Value> {
        self.charge(bytes).err().map(|e| Value::Invalid(e.msg))
    }

    fn take(&mut self, n: u64) -> R<&'a [u8]> {
        let left = (self.data.len() - self.pos) as u64;
        if n > left {
            return self.err(format!(
                "truncated: an argument of {n} bytes but only {left} bytes are left"
            ));
        }
        let s = &self.data[self.pos..self.pos + n as usize];
        self.pos += n as usize;
        Ok(s)
    }

    fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> R<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    fn u32(&mut self) -> R<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    fn u64(&mut self) -> R<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }

    /// A `\n`-terminated argument of the text opcodes (without the newline).
    fn line(&mut self) -> R<&'a [u8]> {
        let rest = &self.data[self.pos..];
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                self.pos += i + 1;
                Ok(&rest[..i])
            }
            None => self.err("truncated: missing end of line"),
        }
    }

    fn line_str(&mut self) -> R<String> {
        let l = self.line()?;
        match std::str::from_utf8(l) {
            Ok(s) => Ok(s.trim_end_matches('\r').to_string()),
            Err(_) => self.err("text argument is not UTF-8"),
        }
    }

    fn push(&mut self, v: Value) -> R<()> {
        if self.nodes.len() >= MAX_NODES {
            return self.err(format!(
                "more than {MAX_NODES} objects: not a state_dict pickle"
            ));
        }
        self.charge(NODE_BYTES + ID_BYTES + Self::heap_bytes(&v))?;
        self.nodes.push(v);
        self.stack.push(self.nodes.len() - 1);
        Ok(())
    }

    /// Heap bytes a new node owns beyond its arena slot.
    fn heap_bytes(v: &Value) -> u64 {
        (match v {
            Value::Str(s) => s.len(),
            Value::Bytes(b) => b.len(),
            Value::Tuple(l) | Value::List(l) | Value::Set(l) => l.len() * ID_BYTES as usize,
            Value::Dict(d) => d.len() * 2 * ID_BYTES as usize,
            Value::Unsupported(g) => g.len(),
            Value::Invalid(m) => m.len(),
            Value::Storage(s) => s.key.len() + s.location.len() + 64,
            Value::Tensor(t) => {
                t.storage.key.len() + t.storage.location.len() + 16 * t.shape.len() + 128
            }
            _ => 0,
        }) as u64
    }

    /// Pushes an existing node again (DUP, GET).
    fn push_ref(&mut self, id: Id) -> R<()> {
        self.charge(ID_BYTES)?;
        self.stack.push(id);
        Ok(())
    }

    fn pop(&mut self) -> R<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow");
        }
        Ok(self.stack.pop().unwrap())
    }

    fn top(&self) -> R<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow (empty stack or only a mark)");
        }
        Ok(*self.stack.last().unwrap())
    }

    /// Pops everything above the topmost mark, and the mark.
    fn pop_mark(&mut self) -> R<Vec<Id>> {
        let Some(m) = self.marks.pop() else {
            return self.err("no mark on the stack");
        };
        Ok(self.stack.split_off(m))
    }

    fn memo_put(&mut self, idx: u64) -> R<()> {
        let top = self.top()?;
        if self.memo.insert(idx, top).is_none() {
            self.charge(MEMO_BYTES)?;
        }
        Ok(())
    }

    fn memo_get(&mut self, idx: u64) -> R<()> {
        match self.memo.get(&idx) {
            Some(&id) => self.push_ref(id),
            None => self.err(format!("memo entry {idx} does not exist")),
        }
    }

    fn str_node(&self, bytes: &[u8]) -> R<Value> {
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Value::Str(s.into())),
            Err(_) => self.err("string is not valid UTF-8"),
        }
    }

    fn int_value(v: i128) -> Value {
        i64::try_from(v).map(Value::Int).unwrap_or(Value::BigInt)
    }

    fn long_bytes(bytes: &[u8]) -> Value {
        if bytes.is_empty() {
            return Value::Int(0);
        }
        if bytes.len() > 8 {
            // Two's complement wider than i64: representable only if it is a sign extension.
            let sign = if bytes[bytes.len() - 1] & 0x80 != 0 {
                0xff
            } else {
                0
            };
            if bytes[8..].iter().any(|&b| b != sign) || (bytes[7] & 0x80 != 0) != (sign == 0xff) {
                return Value::BigInt;
            }
            return Self::long_bytes(&bytes[..8]);
        }
        let mut b = [0u8; 8];
        b[..bytes.len()].copy_from_slice(bytes);
        if bytes[bytes.len() - 1] & 0x80 != 0 {
            for x in &mut b[bytes.len()..] {
                *x = 0xff;
            }
        }
        Value::Int(i64::from_le_bytes(b))
    }

    fn text_int(&self, s: &str) -> R<Value> {
        let t = s.trim().trim_end_matches('L');
        if let Ok(v) = t.parse::<i128>() {
            return Ok(Self::int_value(v));
        }
        if !t.is_empty()
            && t.trim_start_matches(['-', '+'])
                .bytes()
                .all(|b| b.is_ascii_digit())
        {
            return Ok(Value::BigInt);
        }
        self.err(format!("bad integer literal {s:?}"))
    }

    /// A protocol-0 `STRING` argument: a quoted Python literal.
    fn text_string(&self, raw: &[u8]) -> R<Value> {
        let raw = raw.strip_suffix(b"\r").unwrap_or(raw);
        let inner = match raw {
            [q, inner @ .., q2] if (*q == b'\'' || *q == b'"') && q == q2 => inner,
            _ => return self.err("STRING argument is not quoted"),
        };
        let mut out = Vec::with_capacity(inner.len());
        let mut i = 0;
        while i < inner.len() {
            let c = inner[i];
            if c == b'\\' && i + 1 < inner.len() {
                let e = inner[i + 1];
                i += 2;
                match e {
                    b'n' => out.push(b'\n'),
                    b't' => out.push(b'\t'),
                    b'r' => out.push(b'\r'),
                    b'0' => out.push(0),
                    b'x' if i + 2 <= inner.len() => {
                        let h = std::str::from_utf8(&inner[i..i + 2]).ok();
                        match h.and_then(|h| u8::from_str_radix(h, 16).ok()) {
                            Some(b) => out.push(b),
                            None => return self.err("bad \\x escape in STRING"),
                        }
                        i += 2;
                    }
                    other => out.push(other),
                }
            } else {
                out.push(c);
                i += 1;
            }
        }
        Ok(Value::Str(String::from_utf8_lossy(&out).into()))
    }

    fn run(mut self) -> R<Pickle> {
        loop {
            self.op_pos = self.pos;
            if self.pos >= self.data.len() {
                return self.err("truncated: no STOP opcode");
            }
            let code = self.u8()?;
            match code {
                op::PROTO => {
                    let p = self.u8()?;
                    if p > 5 {
                        return self.err(format!("unsupported pickle protocol {p}"));
                    }
                    self.protocol = p;
                }
                op::FRAME => {
                    self.u64()?;
                }
                op::STOP => {
                    let root = self.pop()?;
                    return Ok(Pickle {
                        nodes: self.nodes,
                        root,
                        protocol: self.protocol,
                    });
                }
                op::MARK => self.marks.push(self.stack.len()),
                op::POP => {
                    if self.marks.last() == Some(&self.stack.len()) {
                        // Python pops the mark itself in this case.
                        self.marks.pop();
                    } else {
                        self.pop()?;
                    }
                }
                op::POP_MARK => {
                    self.pop_mark()?;
                }
                op::DUP => {
                    let t = self.top()?;
                    self.push_ref(t)?;
                }
                // --- scalars
                op::NONE => self.push(Value::None)?,
                op::NEWTRUE => self.push(Value::Bool(true))?,
                op::NEWFALSE => self.push(Value::Bool(false))?,
                op::BININT => {
                    let v = self.u32()? as i32;
                    self.push(Value::Int(v as i64))?;
                }
                op::BININT1 => {
                    let v = self.u8()?;
                    self.push(Value::Int(v as i64))?;
                }
                op::BININT2 => {
                    let v = self.u16()?;
                    self.push(Value::Int(v as i64))?;
                }
                op::INT => {
                    let s = self.line_str()?;
                    let v = match s.as_str() {
                        "00" => Value::Bool(false),
                        "01" => Value::Bool(true),
                        _ => self.text_int(&s)?,
                    };
                    self.push(v)?;
                }
                op::LONG => {
                    let s = self.line_str()?;
                    let v = self.text_int(&s)?;
                    self.push(v)?;
                }
                op::LONG1 => {
                    let n = self.u8()? as u64;
                    let b = self.take(n)?;
                    self.push(Self::long_bytes(b))?;
                }
                op::LONG4 => {
                    let n = self.u32()? as i32;
                    if n < 0 {
                        return self.err("LONG4 with a negative length");
                    }
                    let b = self.take(n as u64)?;
                    self.push(Self::long_bytes(b))?;
                }
                op::BINFLOAT => {
                    let b: [u8; 8] = self.take(8)?.try_into().unwrap();
                    self.push(Value::Float(f64::from_be_bytes(b)))?;
                }
                op::FLOAT => {
                    let s = self.line_str()?;
                    match s.trim().parse::<f64>() {
                        Ok(v) => self.push(Value::Float(v))?,
                        Err(_) => return self.err(format!("bad float literal {s:?}")),
                    }
                }
                // --- strings and bytes
                op::SHORT_BINUNICODE => {
                    let n = self.u8()? as u64;
                    let b = self.take(n)?;
                    let v = self.str_node(b)?;
                    self.push(v)?;
                }
                op::BINUNICODE => {
                    let n = self.u32()? as u64;
                    let b = self.take(n)?;
                    let v = self.str_node(b)?;
                    self.push(v)?;
                }
                op::BINUNICODE8 => {
                    let n = self.u64()?;
                    let b = self.take(n)?;
                    let v = self.str_node(b)?;
                    self.push(v)?;
                }
                op::UNICODE => {
                    let b = self.line()?;
                    self.push(Value::Str(String::from_utf8_lossy(b).into()))?;
                }
                op::STRING => {
                    let b = self.line()?;
                    let v = self.text_string(b)?;
                    self.push(v)?;
                }
                op::SHORT_BINSTRING => {
                    let n = self.u8()? as u64;
                    let b = self.take(n)?;
                    self.push(Value::Str(String::from_utf8_lossy(b).into()))?;
                }
                op::BINSTRING => {
                    let n = self.u32()? as i32;
                    if n < 0 {
                        return self.err("BINSTRING with a negative length");
                    }
                    let b = self.take(n as u64)?;
                    self.push(Value::Str(String::from_utf8_lossy(b).into()))?;
                }
                op::SHORT_BINBYTES => {
                    let n = self.u8()? as u64;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                op::BINBYTES => {
                    let n = self.u32()? as u64;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                op::BINBYTES8 | op::BYTEARRAY8 => {
                    let n = self.u64()?;
                    let b = self.take(n)?.to_vec();
                    self.push(Value::Bytes(b))?;
                }
                op::NEXT_BUFFER | op::READONLY_BUFFER => {
                    return self.err("out-of-band buffers (pickle protocol 5) are not supported");
                }
                // --- containers
                op::EMPTY_TUPLE => self.push(Value::Tuple(Vec::new()))?,
                op::TUPLE => {
                    let items = self.pop_mark()?;
                    self.push(Value::Tuple(items))?;
                }
                op::TUPLE1 | op::TUPLE2 | op::TUPLE3 => {
                    let n = (code - op::TUPLE1 + 1) as usize;
                    let mut items = Vec::with_capacity(n);
                    for _ in 0..n {
                        items.push(self.pop()?);
                    }
                    items.reverse();
                    self.push(Value::Tuple(items))?;
                }
                op::EMPTY_LIST => self.push(Value::List(Vec::new()))?,
                op::LIST => {
                    let items = self.pop_mark()?;
                    self.push(Value::List(items))?;
                }
                op::APPEND => {
                    let v = self.pop()?;
                    let t = self.top()?;
                    self.extend_list(t, &[v])?;
                }
                op::APPENDS => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    self.extend_list(t, &items)?;
                }
                op::EMPTY_DICT => self.push(Value::Dict(Vec::new()))?,
                op::DICT => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return self.err("DICT with an odd number of items");
                    }
                    let pairs = items.chunks_exact(2).map(|c| (c[0], c[1])).collect();
                    self.push(Value::Dict(pairs))?;
                }
                op::SETITEM => {
                    let v = self.pop()?;
                    let k = self.pop()?;
                    let t = self.top()?;
                    self.set_items(t, &[k, v])?;
                }
                op::SETITEMS => {
                    let items = self.pop_mark()?;
                    if items.len() % 2 != 0 {
                        return self.err("SETITEMS with an odd number of items");
                    }
                    let t = self.top()?;
                    self.set_items(t, &items)?;
                }
                op::EMPTY_SET => self.push(Value::Set(Vec::new()))?,
                op::FROZENSET => {
                    let items = self.pop_mark()?;
                    self.push(Value::Set(items))?;
                }
                op::ADDITEMS => {
                    let items = self.pop_mark()?;
                    let t = self.top()?;
                    self.charge(items.len() as u64 * ID_BYTES)?;
                    match &mut self.nodes[t] {
                        Value::Set(s) => s.extend(items),
                        Value::Unsupported(_) => {}
                        other => {
                            let k = other.kind();
                            return self.err(format!("ADDITEMS on {k}"));
                        }
                    }
                }
                // --- memo
                op::PUT => {
                    let s = self.line_str()?;
                    match s.trim().parse::<u64>() {
                        Ok(i) if i <= MAX_TEXT_MEMO => self.memo_put(i)?,
                        _ => return self.err(format!("bad PUT index {s:?}")),
                    }
                }
                op::BINPUT => {
                    let i = self.u8()? as u64;
                    self.memo_put(i)?;
                }
                op::LONG_BINPUT => {
                    let i = self.u32()? as u64;
                    self.memo_put(i)?;
                }
                op::MEMOIZE => {
                    let i = self.memo.len() as u64;
                    self.memo_put(i)?;
                }
                op::GET => {
                    let s = self.line_str()?;
                    match s.trim().parse::<u64>() {
                        Ok(i) => self.memo_get(i)?,
                        Err(_) => return self.err(format!("bad GET index {s:?}")),
                    }
                }
                op::BINGET => {
                    let i = self.u8()? as u64;
                    self.memo_get(i)?;
                }
                op::LONG_BINGET => {
                    let i = self.u32()? as u64;
                    self.memo_get(i)?;
                }
                // --- globals and objects (nothing is ever imported or called)
                op::GLOBAL => {
                    let module = self.line_str()?.into();
                    let name = self.line_str()?.into();
                    self.push(Value::Global { module, name })?;
                }
                op::STACK_GLOBAL => {
                    let name = self.pop()?;
                    let module = self.pop()?;
                    match (&self.nodes[module], &self.nodes[name]) {
                        (Value::Str(module), Value::Str(name)) => {
                            let (module, name) = (module.clone(), name.clone());
                            // Shared, not copied: charged as a node only.
                            self.charge(NODE_BYTES + ID_BYTES)?;
                            self.nodes.push(Value::Global { module, name });
                            self.stack.push(self.nodes.len() - 1);
                        }
                        _ => return self.err("STACK_GLOBAL needs two strings"),
                    }
                }
                op::REDUCE => {
                    let args = self.pop()?;
                    let func = self.pop()?;
                    let v = self.reduce(func, args)?;
                    self.push(v)?;
                }
                op::BUILD => {
                    // Sets state on the object below (OrderedDict `_metadata`, tensor
                    // attributes, objects we do not build): nothing to keep.
                    self.pop()?;
                    self.top()?;
                }
                op::NEWOBJ => {
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.instantiate(cls)?;
                    self.push(v)?;
                }
                op::NEWOBJ_EX => {
                    let _kwargs = self.pop()?;
                    let _args = self.pop()?;
                    let cls = self.pop()?;
                    let v = self.instantiate(cls)?;
                    self.push(v)?;
                }
                op::OBJ => {
                    let items = self.pop_mark()?;
                    let Some(&cls) = items.first() else {
                        return self.err("OBJ without a class");
                    };
                    let v = self.instantiate(cls)?;
                    self.push(v)?;
                }
                op::INST => {
                    let module = self.line_str()?;
                    let name = self.line_str()?;
                    self.pop_mark()?;
                    self.push(Value::Unsupported(format!("{module}.{name}").into()))?;
                }
                op::PERSID => {
                    let pid = self.line_str()?;
                    self.push(Value::Unsupported(format!("persistent id {pid:?}").into()))?;
                }
                op::BINPERSID => {
                    let pid = self.pop()?;
                    let v = self.persistent_load(pid);
                    self.push(v)?;
                }
                op::EXT1 | op::EXT2 | op::EXT4 => {
                    return self.err("extension-registry opcodes (EXT1/2/4) are not supported");
                }
                other => return self.err(format!("unknown opcode 0x{other:02x}")),
            }
        }
    }

    fn extend_list(&mut self, target: Id, items: &[Id]) -> R<()> {
        self.charge(items.len() as u64 * ID_BYTES)?;
        match &mut self.nodes[target] {
            Value::List(l) => {
                l.extend_from_slice(items);
                Ok(())
            }
            // `.append` on an object we did not build: ignored with it.
            Value::Unsupported(_) | Value::Invalid(_) => Ok(()),
            other => {
                let k = other.kind();
                self.err(format!("APPEND to {k}"))
            }
        }
    }

    fn set_items(&mut self, target: Id, items: &[Id]) -> R<()> {
        self.charge(items.len() as u64 * ID_BYTES)?;
        match &mut self.nodes[target] {
            Value::Dict(d) => {
                d.extend(items.chunks_exact(2).map(|c| (c[0], c[1])));
                Ok(())
            }
            Value::Unsupported(_) | Value::Invalid(_) => Ok(()),
            other => {
                let k = other.kind();
                self.err(format!("SETITEM on {k}"))
            }
        }
    }

    fn global_name(&self, id: Id) -> Option<(&str, &str)> {
        match &self.nodes[id] {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// `NEWOBJ`/`OBJ`: instances of classes are never built.
    fn instantiate(&self, cls: Id) -> R<Value> {
        match &self.nodes[cls] {
            Value::Global { module, name } => Ok(Self::unsupported(module, name)),
            Value::Unsupported(g) => Ok(Value::Unsupported(g.clone())),
            other => self.err(format!(
                "object creation with {} as the class",
                other.kind()
            )),
        }
    }

    /// The opaque node of an unsupported global (the name is cut to a readable length, so that
    /// a huge module string is never copied).
    fn unsupported(module: &str, name: &str) -> Value {
        let cut = |s: &str| -> String {
            if s.len() <= 200 {
                s.to_string()
            } else {
                let mut e = 200;
                while !s.is_char_boundary(e) {
                    e -= 1;
                }
                format!("{}...", &s[..e])
            }
        };
        Value::Unsupported(format!("{}.{}", cut(module), cut(name)).into())
    }

    fn reduce(&self, func: Id, args: Id) -> R<Value> {
        let (module, name) = match &self.nodes[func] {
            Value::Global { module, name } => (&**module, &**name),
            Value::Unsupported(g) => return Ok(Value::Unsupported(g.clone())),
            Value::Invalid(m) => return Ok(Value::Invalid(m.clone())),
            other => return self.err(format!("REDUCE calls {}, not a global", other.kind())),
        };
        let Value::Tuple(args) = &self.nodes[args] else {
            return self.err(format!(
                "REDUCE arguments of `{module}.{name}` are {}, not a tuple",
                self.nodes[args].kind()
            ));
        };
        let v = self.call(module, name, args, 0);
        // The work of a call is bounded by what it allocates; a failed budget check inside a
        // call is an error of the whole parse.
        match &v {
            Value::Invalid(m) if self.budget.get() == 0 => self.err(m.clone()),
            _ => Ok(v),
        }
    }

    /// The value a supported global returns for `args`, interpreted, not executed.
    fn call(&self, module: &str, name: &str, args: &[Id], depth: u32) -> Value {
        match (module, name) {
            ("collections", "OrderedDict") | ("builtins" | "__builtin__", "dict") => {
                self.ordered_dict(args, &format!("{module}.{name}"))
            }
            ("torch._utils", "_rebuild_tensor_v2") | ("torch._utils", "_rebuild_tensor") => {
                self.rebuild_tensor(args)
            }
            // torch >= 2.3 for dtypes without a typed storage: an untyped (byte) storage plus
            // the dtype, `(storage, offset, size, stride, requires_grad, hooks, dtype[, metadata])`.
            ("torch._utils", "_rebuild_tensor_v3") => {
                let dtype = match args.get(6).and_then(|&d| self.global_name(d)) {
                    Some(("torch", n)) => match DType::from_torch_dtype(n) {
                        Some(d) => d,
                        None => {
                            return Value::Invalid(format!("unsupported tensor dtype torch.{n}"))
                        }
                    },
                    _ => return Value::Invalid("_rebuild_tensor_v3 without a dtype".into()),
                };
                match self.rebuild_tensor(args) {
                    Value::Tensor(mut t) => {
                        let s = &mut t.storage;
                        if s.dtype != DType::U8 || s.numel % dtype.size() as u64 != 0 {
                            return Value::Invalid(format!(
                                "_rebuild_tensor_v3: a {}-byte {} storage cannot hold {}",
                                s.numel,
                                s.dtype.torch_name(),
                                dtype.torch_name()
                            ));
                        }
                        s.dtype = dtype;
                        s.numel /= dtype.size() as u64;
                        Value::Tensor(t)
                    }
                    other => other,
                }
            }
            ("torch._utils", "_rebuild_parameter")
            | ("torch._utils", "_rebuild_parameter_with_state") => match args.first() {
                Some(&d) => match &self.nodes[d] {
                    Value::Tensor(t) => {
                        match self.charge_or_invalid(Self::heap_bytes(&self.nodes[d])) {
                            Some(e) => e,
                            None => Value::Tensor(t.clone()),
                        }
                    }
                    Value::Unsupported(g) => Value::Unsupported(g.clone()),
                    other => Value::Invalid(format!("_rebuild_parameter of {}", other.kind())),
                },
                None => Value::Invalid("_rebuild_parameter without arguments".into()),
            },
            // `Tensor.__reduce_ex__` of a tensor with Python attributes:
            // `_rebuild_from_type_v2(func, new_type, args, state)`.
            ("torch._tensor", "_rebuild_from_type_v2") if depth == 0 => {
                let [f, ty, inner, ..] = args else {
                    return Value::Invalid("_rebuild_from_type_v2 needs 4 arguments".into());
                };
                match self.global_name(*ty) {
                    Some(("torch", "Tensor")) | Some(("torch.nn.parameter", "Parameter")) => {}
                    Some((m, n)) => return Self::unsupported(m, n),
                    None => return Value::Invalid("_rebuild_from_type_v2: bad type".into()),
                }
                let (Some((fm, fname)), Value::Tuple(inner)) =
                    (self.global_name(*f), &self.nodes[*inner])
                else {
                    return Value::Invalid("_rebuild_from_type_v2: bad function".into());
                };
                self.call(fm, fname, inner, depth + 1)
            }
            _ => Self::unsupported(module, name),
        }
    }

    fn ordered_dict(&self, args: &[Id], what: &str) -> Value {
        match args {
            [] => Value::Dict(Vec::new()),
            [items] => match &self.nodes[*items] {
                Value::List(l) | Value::Tuple(l) => {
                    if let Some(e) = self.charge_or_invalid(l.len() as u64 * 2 * ID_BYTES) {
                        return e;
                    }
                    let mut pairs = Vec::with_capacity(l.len());
                    for &p in l {
                        match &self.nodes[p] {
                            Value::Tuple(kv) | Value::List(kv) if kv.len() == 2 => {
                                pairs.push((kv[0], kv[1]))
                            }
                            _ => return Value::Invalid(format!("{what} of a non-pair item")),
                        }
                    }
                    Value::Dict(pairs)
                }
                Value::Dict(d) => match self.charge_or_invalid(d.len() as u64 * 2 * ID_BYTES) {
                    Some(e) => e,
                    None => Value::Dict(d.clone()),
                },
                other => Value::Invalid(format!("{what} of {}", other.kind())),
            },
            _ => Value::Invalid(format!("{what} with {} arguments", args.len())),
        }
    }

    fn int_tuple(&self, id: Id, what: &str) -> Result<Vec<u64>, String> {
        let Value::Tuple(items) = &self.nodes[id] else {
            return Err(format!("{what} is {}, not a tuple", self.nodes[id].kind()));
        };
        if items.len() > MAX_DIMS {
            return Err(format!(
                "{what} has {} dimensions (at most {MAX_DIMS})",
                items.len()
            ));
        }
        items
            .iter()
            .map(|&i| match &self.nodes[i] {
                Value::Int(v) if *v >= 0 => Ok(*v as u64),
                Value::Int(v) => Err(format!("{what} has a negative entry {v}")),
                other => Err(format!("{what} has {} entry", other.kind())),
            })
            .collect()
    }

    /// `_rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad, backward_hooks[, metadata])`.
    fn rebuild_tensor(&self, args: &[Id]) -> Value {
        let inner = || -> Result<TensorRef, String> {
            if args.len() < 4 {
                return Err(format!("_rebuild_tensor_v2 with {} arguments", args.len()));
            }
            let storage = match &self.nodes[args[0]] {
                Value::Storage(s) => {
                    self.charge((s.key.len() + s.location.len()) as u64)
                        .map_err(|e| e.msg)?;
                    (**s).clone()
                }
                other => return Err(format!("tensor storage is {}", other.kind())),
            };
            let offset = match &self.nodes[args[1]] {
                Value::Int(v) if *v >= 0 => *v as u64,
                other => return Err(format!("storage offset is {}", other.kind())),
            };
            let shape = self.int_tuple(args[2], "tensor size")?;
            let stride = self.int_tuple(args[3], "tensor stride")?;
            if shape.len() != stride.len() {
                return Err(format!(
                    "tensor size has {} dimensions but stride has {}",
                    shape.len(),
                    stride.len()
                ));
            }
            Ok(TensorRef {
                storage,
                offset,
                shape,
                stride,
            })
        };
        match inner() {
            Ok(t) => Value::Tensor(Box::new(t)),
            Err(m) => Value::Invalid(m),
        }
    }

    /// `torch.load`'s `persistent_load` for `('storage', storage_type, key, location, numel)`.
    fn persistent_load(&self, pid: Id) -> Value {
        let Value::Tuple(items) = &self.nodes[pid] else {
            return Value::Unsupported(
                format!("persistent id of {}", self.nodes[pid].kind()).into(),
            );
        };
        let tag = items.first().map(|&i| &self.nodes[i]);
        if !matches!(tag, Some(Value::Str(s)) if &**s == "storage") || items.len() != 5 {
            return Value::Unsupported("persistent id other than ('storage', ...)".into());
        }
        let dtype = match self.global_name(items[1]) {
            Some(("torch", n)) => match DType::from_torch_storage(n) {
                Some(d) => d,
                None => return Value::Invalid(format!("unsupported storage type torch.{n}")),
            },
            Some((m, n)) => return Value::Invalid(format!("unsupported storage type {m}.{n}")),
            None => return Value::Invalid("storage type is not a global".into()),
        };
        let key = match &self.nodes[items[2]] {
            Value::Str(s) => s.to_string(),
            other => return Value::Invalid(format!("storage key is {}", other.kind())),
        };
        let location = match &self.nodes[items[3]] {
            Value::Str(s) => s.to_string(),
            other => return Value::Invalid(format!("storage location is {}", other.kind())),
        };
        let numel = match &self.nodes[items[4]] {
            Value::Int(v) if *v >= 0 => *v as u64,
            other => return Value::Invalid(format!("storage size is {}", other.kind())),
        };
        Value::Storage(Box::new(StorageRef {
            dtype,
            key,
            location,
            numel,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(bytes: &[u8]) -> Pickle {
        parse(bytes).unwrap_or_else(|e| panic!("{e}"))
    }

    fn root(bytes: &[u8]) -> Value {
        let pk = p(bytes);
        pk.nodes[pk.root].clone()
    }

    #[test]
    fn scalars() {
        assert_eq!(root(b"\x80\x02K\x07."), Value::Int(7));
        assert_eq!(root(b"\x80\x02J\xff\xff\xff\xff."), Value::Int(-1));
        assert_eq!(root(b"\x80\x02M\x00\x01."), Value::Int(256));
        assert_eq!(root(b"\x80\x02\x8a\x02\x00\x80."), Value::Int(-32768));
        assert_eq!(root(b"\x80\x02\x8a\x00."), Value::Int(0));
        assert_eq!(
            root(b"\x80\x02\x8a\x09\x00\x00\x00\x00\x00\x00\x00\x00\x01."),
            Value::BigInt
        );
        assert_eq!(
            root(b"\x80\x02\x8a\x09\xff\xff\xff\xff\xff\xff\xff\xff\xff."),
            Value::Int(-1)
        );
        assert_eq!(root(b"I42\n."), Value::Int(42));
        assert_eq!(root(b"I01\n."), Value::Bool(true));
        assert_eq!(root(b"L123L\n."), Value::Int(123));
        assert_eq!(root(b"L123456789012345678901234567890L\n."), Value::BigInt);
        assert_eq!(root(b"F0.5\n."), Value::Float(0.5));
        assert_eq!(
            root(b"\x80\x02G?\xe0\x00\x00\x00\x00\x00\x00."),
            Value::Float(0.5)
        );
        assert_eq!(root(b"N."), Value::None);
        assert_eq!(root(b"\x80\x02\x88."), Value::Bool(true));
        assert_eq!(root(b"\x80\x04\x8c\x03abc."), Value::Str("abc".into()));
        assert_eq!(root(b"X\x02\x00\x00\x00hi."), Value::Str("hi".into()));
        assert_eq!(root(b"S'a\\nb'\n."), Value::Str("a\nb".into()));
        assert_eq!(root(b"\x80\x03C\x02\x01\x02."), Value::Bytes(vec![1, 2]));
        assert_eq!(root(b"Vhello\n."), Value::Str("hello".into()));
    }

    #[test]
    fn containers_and_memo() {
        // {'a': [1, 2], 'b': (3,)} with memo sharing of the list
        let pk =
            p(b"\x80\x02}q\x00(X\x01\x00\x00\x00a]q\x01(K\x01K\x02eX\x01\x00\x00\x00bK\x03\x85u.");
        let (items, non_str) = pk.dict_items(pk.root).unwrap();
        assert_eq!(non_str, 0);
        assert_eq!(items.len(), 2);
        let Value::List(l) = pk.get(items[0].1) else {
            panic!()
        };
        assert_eq!(l.len(), 2);
        let Value::Tuple(t) = pk.get(items[1].1) else {
            panic!()
        };
        assert_eq!(pk.get(t[0]), &Value::Int(3));
        // A list memoised empty and filled later is seen filled through the memo.
        let pk = p(b"\x80\x02]q\x00(K\x01K\x02eh\x00\x86.");
        let Value::Tuple(t) = pk.get(pk.root) else {
            panic!()
        };
        assert_eq!(t[0], t[1]);
        assert_eq!(pk.get(t[1]), &Value::List(vec![1, 2]));
        // Protocol 4 MEMOIZE + FRAME.
        let pk = p(b"\x80\x04\x95\x05\x00\x00\x00\x00\x00\x00\x00]\x94h\x00\x86.");
        let Value::Tuple(t) = pk.get(pk.root) else {
            panic!()
        };
        assert_eq!(t[0], t[1]);
    }

    #[test]
    fn duplicate_keys_last_wins_at_first_position() {
        let pk = p(b"(X\x01\x00\x00\x00aK\x01X\x01\x00\x00\x00bK\x02X\x01\x00\x00\x00aK\x03d.");
        let (items, _) = pk.dict_items(pk.root).unwrap();
        assert_eq!(
            items.iter().map(|(k, _)| k.as_str()).collect::<Vec<_>>(),
            ["a", "b"]
        );
        assert_eq!(pk.get(items[0].1), &Value::Int(3));
        assert_eq!(pk.get(pk.dict_get(pk.root, "a").unwrap()), &Value::Int(3));
    }

    #[test]
    fn forbidden_globals_are_never_called() {
        // os.system('echo pwned') through GLOBAL + REDUCE
        let v = root(b"\x80\x02cos\nsystem\nX\x0a\x00\x00\x00echo pwned\x85R.");
        assert_eq!(v, Value::Unsupported("os.system".into()));
        // ... and through STACK_GLOBAL
        let v = root(b"\x80\x04\x8c\x02os\x8c\x06system\x93\x8c\x02ls\x85R.");
        assert_eq!(v, Value::Unsupported("os.system".into()));
        // builtins.eval via NEWOBJ / INST / OBJ
        let v = root(b"\x80\x02cbuiltins\neval\n)\x81.");
        assert_eq!(v, Value::Unsupported("builtins.eval".into()));
        let v = root(b"(X\x01\x00\x00\x001ios\nsystem\n.");
        assert_eq!(v, Value::Unsupported("os.system".into()));
        // BUILD, SETITEMS and APPENDS on the unsupported object are ignored.
        let v = root(b"\x80\x02cnumpy\nscalar\n)R}b(K\x02K\x03u(K\x01e.");
        assert_eq!(v, Value::Unsupported("numpy.scalar".into()));
    }

    #[test]
    fn tensor_rebuild() {
        // _rebuild_tensor_v2(persid(('storage', FloatStorage, '0', 'cpu', 6)), 1, (2, 2), (3, 1), False, OrderedDict())
        let mut b = b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(".to_vec();
        b.extend_from_slice(b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x06tQ");
        b.extend_from_slice(
            b"K\x01K\x02K\x02\x86K\x03K\x01\x86\x89ccollections\nOrderedDict\n)RtR.",
        );
        let v = root(&b);
        let Value::Tensor(t) = v else { panic!("{v:?}") };
        assert_eq!(
            t.storage,
            StorageRef {
                dtype: DType::F32,
                key: "0".into(),
                location: "cpu".into(),
                numel: 6
            }
        );
        assert_eq!(
            (t.offset, t.shape.clone(), t.stride.clone()),
            (1, vec![2, 2], vec![3, 1])
        );
        assert!(!t.is_contiguous());
        assert_eq!(t.storage_end(), Some(6));
        // _rebuild_parameter(tensor, True, OrderedDict()) is the tensor.
        let mut pb = b"\x80\x02ctorch._utils\n_rebuild_parameter\n(".to_vec();
        pb.extend_from_slice(&b[2..b.len() - 1]);
        pb.extend_from_slice(b"\x88ccollections\nOrderedDict\n)RtR.");
        assert!(matches!(root(&pb), Value::Tensor(_)));
    }

    fn tensor_args(storage_type: &str, numel: u8) -> Vec<u8> {
        let mut b = b"(X\x07\x00\x00\x00storagectorch\n".to_vec();
        b.extend_from_slice(storage_type.as_bytes());
        b.extend_from_slice(b"\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK");
        b.push(numel);
        b.extend_from_slice(b"tQK\x00K\x02\x85K\x01\x85\x89ccollections\nOrderedDict\n)R");
        b
    }

    #[test]
    fn tensor_rebuild_v3_and_from_type() {
        // _rebuild_tensor_v3(untyped 8-byte storage, 0, (2,), (1,), False, {}, torch.float32)
        let mut b = b"\x80\x02ctorch._utils\n_rebuild_tensor_v3\n(".to_vec();
        b.extend(tensor_args("UntypedStorage", 8));
        b.extend_from_slice(b"ctorch\nfloat32\ntR.");
        let Value::Tensor(t) = root(&b) else { panic!() };
        assert_eq!((t.storage.dtype, t.storage.numel), (DType::F32, 2));
        // a 7-byte storage cannot hold float32
        let mut b = b"\x80\x02ctorch._utils\n_rebuild_tensor_v3\n(".to_vec();
        b.extend(tensor_args("UntypedStorage", 7));
        b.extend_from_slice(b"ctorch\nfloat32\ntR.");
        assert!(matches!(root(&b), Value::Invalid(m) if m.contains("cannot hold")));
        // _rebuild_from_type_v2(_rebuild_tensor_v2, torch.Tensor, (args...), {})
        let mut b = b"\x80\x02ctorch._tensor\n_rebuild_from_type_v2\n(ctorch._utils\n_rebuild_tensor_v2\nctorch\nTensor\n(".to_vec();
        b.extend(tensor_args("HalfStorage", 2));
        b.extend_from_slice(b"t}tR.");
        let Value::Tensor(t) = root(&b) else { panic!() };
        assert_eq!((t.storage.dtype, t.shape.clone()), (DType::F16, vec![2]));
        // ... with a tensor subclass: not built
        let mut b = b"\x80\x02ctorch._tensor\n_rebuild_from_type_v2\n(ctorch._utils\n_rebuild_tensor_v2\ncmylib\nFancyTensor\n(".to_vec();
        b.extend(tensor_args("HalfStorage", 2));
        b.extend_from_slice(b"t}tR.");
        assert_eq!(root(&b), Value::Unsupported("mylib.FancyTensor".into()));
    }

    #[test]
    fn bad_tensor_arguments_are_invalid_values_not_errors() {
        let v = root(b"\x80\x02ctorch._utils\n_rebuild_tensor_v2\n(K\x01K\x00))\x89tR.");
        assert!(
            matches!(v, Value::Invalid(ref m) if m.contains("storage")),
            "{v:?}"
        );
        let v = root(b"\x80\x02(X\x07\x00\x00\x00storagectorch\nComplexFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x01tQ.");
        assert!(
            matches!(v, Value::Invalid(ref m) if m.contains("ComplexFloatStorage")),
            "{v:?}"
        );
    }

    #[test]
    fn malformed_inputs_are_errors() {
        for (bytes, needle) in [
            (&b""[..], "no STOP"),
            (b"\x80\x02", "no STOP"),
            (b"\x80\x06N.", "protocol 6"),
            (b"X\xff\xff\xff\xff", "truncated"),
            (b"\x8e\xff\xff\xff\xff\xff\xff\xff\xffab", "truncated"),
            (b"\x8b\xff\xff\xff\x7f", "truncated"),
            (b"h\x05.", "memo entry 5"),
            (b".", "underflow"),
            (b"(.", "underflow"),
            (b"t.", "no mark"),
            (b"K\x01K\x02a.", "APPEND to an int"),
            (b"\xff", "unknown opcode"),
            (b"\x82\x01.", "extension"),
            (b"\x80\x05\x97.", "out-of-band"),
            (b"X\x02\x00\x00\x00\xff\xfe.", "UTF-8"),
            (b"K\x01K\x02R.", "not a global"),
        ] {
            let e = parse(bytes).expect_err(&format!("{bytes:?} must fail"));
            assert!(e.msg.contains(needle), "{bytes:?}: {e}");
        }
    }

    /// Issue 15.1: a big string memoised once and fed to STACK_GLOBAL thousands of times is
    /// shared, not copied (it used to be 2000 × 16 MiB).
    #[test]
    fn stack_global_shares_memoised_strings() {
        let n = 4 << 20;
        let mut b = b"\x80\x04X".to_vec();
        b.extend_from_slice(&(n as u32).to_le_bytes());
        b.extend(std::iter::repeat_n(b'a', n));
        b.push(0x94); // MEMOIZE -> 0
        for _ in 0..2000 {
            b.extend_from_slice(b"h\x00h\x00\x930");
        }
        b.extend_from_slice(b"0N.");
        let pk = p(&b);
        let Value::Str(s) = &pk.nodes[0] else {
            panic!()
        };
        assert!(Arc::strong_count(s) > 4000, "{}", Arc::strong_count(s));
    }

    /// The budget is proportional to the input: memo and stack growth are charged too.
    #[test]
    fn memo_and_dup_growth_are_charged() {
        let mut b = b"\x80\x04N".to_vec();
        b.extend(std::iter::repeat_n(0x94u8, 100_000)); // MEMOIZE
        b.push(b'.');
        assert!(parse(&b).is_ok());
        let e = parse_with_budget(&b, 1 << 20).unwrap_err();
        assert!(e.msg.contains("amplifying"), "{e}");
        let mut b = b"N".to_vec();
        b.extend(std::iter::repeat_n(b'2', 200_000)); // DUP
        b.push(b'.');
        assert!(parse_with_budget(&b, 1 << 20).is_err());
        assert_eq!(budget_for(1000), 32 * 1000 + (256 << 20));
    }

    #[test]
    fn deep_nesting_does_not_recurse() {
        // 200k nested 1-tuples: building and dropping must not overflow the stack.
        let mut b = vec![b')'];
        b.extend(std::iter::repeat_n(0x85u8, 200_000));
        b.push(b'.');
        let pk = p(&b);
        assert_eq!(pk.nodes.len(), 200_001);
        drop(pk);
        // A list containing itself.
        let pk = p(b"]q\x00h\x00a.");
        assert_eq!(pk.get(pk.root), &Value::List(vec![pk.root]));
    }
}
