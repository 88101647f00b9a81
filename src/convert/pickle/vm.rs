//! The pickle machine: opcodes, stack, marks and memo, each allocation charged against the
//! budget. Calls are interpreted in [`super::torch`].

use super::*;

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

impl<'a> Unpickler<'a> {
    pub(super) fn err<T>(&self, msg: impl Into<String>) -> R<T> {
        Err(PickleError {
            offset: self.op_pos,
            msg: msg.into(),
        })
    }

    /// Charges `bytes` against the memory budget.
    pub(super) fn charge(&self, bytes: u64) -> R<()> {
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
    pub(super) fn charge_or_invalid(&self, bytes: u64) -> Option<Value> {
        self.charge(bytes).err().map(|e| Value::Invalid(e.msg))
    }

    pub(super) fn take(&mut self, n: u64) -> R<&'a [u8]> {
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

    pub(super) fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    pub(super) fn u16(&mut self) -> R<u16> {
        Ok(u16::from_le_bytes(self.take(2)?.try_into().unwrap()))
    }
    pub(super) fn u32(&mut self) -> R<u32> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().unwrap()))
    }
    pub(super) fn u64(&mut self) -> R<u64> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().unwrap()))
    }

    /// A `\n`-terminated argument of the text opcodes (without the newline).
    pub(super) fn line(&mut self) -> R<&'a [u8]> {
        let rest = &self.data[self.pos..];
        match rest.iter().position(|&b| b == b'\n') {
            Some(i) => {
                self.pos += i + 1;
                Ok(&rest[..i])
            }
            None => self.err("truncated: missing end of line"),
        }
    }

    pub(super) fn line_str(&mut self) -> R<String> {
        let l = self.line()?;
        match std::str::from_utf8(l) {
            Ok(s) => Ok(s.trim_end_matches('\r').to_string()),
            Err(_) => self.err("text argument is not UTF-8"),
        }
    }

    pub(super) fn push(&mut self, v: Value) -> R<()> {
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
    pub(super) fn heap_bytes(v: &Value) -> u64 {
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
    pub(super) fn push_ref(&mut self, id: Id) -> R<()> {
        self.charge(ID_BYTES)?;
        self.stack.push(id);
        Ok(())
    }

    pub(super) fn pop(&mut self) -> R<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow");
        }
        Ok(self.stack.pop().unwrap())
    }

    pub(super) fn top(&self) -> R<Id> {
        let floor = self.marks.last().copied().unwrap_or(0);
        if self.stack.len() <= floor {
            return self.err("stack underflow (empty stack or only a mark)");
        }
        Ok(*self.stack.last().unwrap())
    }

    /// Pops everything above the topmost mark, and the mark.
    pub(super) fn pop_mark(&mut self) -> R<Vec<Id>> {
        let Some(m) = self.marks.pop() else {
            return self.err("no mark on the stack");
        };
        Ok(self.stack.split_off(m))
    }

    pub(super) fn memo_put(&mut self, idx: u64) -> R<()> {
        let top = self.top()?;
        if self.memo.insert(idx, top).is_none() {
            self.charge(MEMO_BYTES)?;
        }
        Ok(())
    }

    pub(super) fn memo_get(&mut self, idx: u64) -> R<()> {
        match self.memo.get(&idx) {
            Some(&id) => self.push_ref(id),
            None => self.err(format!("memo entry {idx} does not exist")),
        }
    }

    pub(super) fn str_node(&self, bytes: &[u8]) -> R<Value> {
        match std::str::from_utf8(bytes) {
            Ok(s) => Ok(Value::Str(s.into())),
            Err(_) => self.err("string is not valid UTF-8"),
        }
    }

    pub(super) fn int_value(v: i128) -> Value {
        i64::try_from(v).map(Value::Int).unwrap_or(Value::BigInt)
    }

    pub(super) fn long_bytes(bytes: &[u8]) -> Value {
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

    pub(super) fn text_int(&self, s: &str) -> R<Value> {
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
    pub(super) fn text_string(&self, raw: &[u8]) -> R<Value> {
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

    pub(super) fn run(mut self) -> R<Pickle> {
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

    pub(super) fn extend_list(&mut self, target: Id, items: &[Id]) -> R<()> {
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

    pub(super) fn set_items(&mut self, target: Id, items: &[Id]) -> R<()> {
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
}
