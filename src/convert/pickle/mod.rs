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

mod torch;
mod value;
mod vm;

use std::cell::Cell;
use std::collections::HashMap;

pub use value::*;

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

#[cfg(test)]
mod tests {
    use std::sync::Arc;

    use super::*;
    use crate::tensorio::dtype::DType;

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

    /// A big string memoised once and fed to STACK_GLOBAL thousands of times is shared, not
    /// copied: the budget holds with one copy, where a copy per use would be 2000 × 16 MiB.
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
