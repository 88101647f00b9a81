//! The value graph a pickle decodes into: an arena of [`Value`]s referring to each other by
//! [`Id`], with the tensor and storage references a state_dict holds.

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
