//! What the pickle machine builds for `REDUCE`/`NEWOBJ`/`BUILD`: the handful of globals a
//! state_dict needs (`OrderedDict`, the tensor rebuilds, storages through persistent ids);
//! anything else is an opaque [`Value::Unsupported`].

use super::*;
use crate::tensorio::dtype::DType;

impl Unpickler<'_> {
    pub(super) fn global_name(&self, id: Id) -> Option<(&str, &str)> {
        match &self.nodes[id] {
            Value::Global { module, name } => Some((module, name)),
            _ => None,
        }
    }

    /// `NEWOBJ`/`OBJ`: instances of classes are never built.
    pub(super) fn instantiate(&self, cls: Id) -> R<Value> {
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
    pub(super) fn unsupported(module: &str, name: &str) -> Value {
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

    pub(super) fn reduce(&self, func: Id, args: Id) -> R<Value> {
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
    pub(super) fn call(&self, module: &str, name: &str, args: &[Id], depth: u32) -> Value {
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

    pub(super) fn ordered_dict(&self, args: &[Id], what: &str) -> Value {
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

    pub(super) fn int_tuple(&self, id: Id, what: &str) -> Result<Vec<u64>, String> {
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
    pub(super) fn rebuild_tensor(&self, args: &[Id]) -> Value {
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
    pub(super) fn persistent_load(&self, pid: Id) -> Value {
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
