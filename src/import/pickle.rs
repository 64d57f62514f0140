//! A restricted unpickler for PyTorch state dicts. It interprets the pickle opcodes that
//! `torch.save` writes as plain data and executes nothing: a GLOBAL is accepted only from a
//! short allow-list (OrderedDict, the tensor rebuild functions, the storage types), and a
//! REDUCE only calls those, by building the value here. Anything else is refused with the
//! global's name.
//!
//! Why not `candle_core::pickle`: it executes nothing either, but it deep-clones memo
//! entries (a few dozen bytes of pickle can ask for 2⁴⁰ objects), keeps unknown globals as
//! data and skips what it does not recognise, so it can neither refuse a hostile file by name
//! nor bound its memory. Here memo entries are shared (`Rc`), and the input is bounded.

use std::cell::RefCell;
use std::rc::Rc;

/// The element types of torch storages this reader knows.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum StorageType {
    F32,
    F64,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl StorageType {
    fn from_class(name: &str) -> Option<Self> {
        Some(match name {
            "FloatStorage" => StorageType::F32,
            "DoubleStorage" => StorageType::F64,
            "HalfStorage" => StorageType::F16,
            "BFloat16Storage" => StorageType::BF16,
            "LongStorage" => StorageType::I64,
            "IntStorage" => StorageType::I32,
            "ShortStorage" => StorageType::I16,
            "CharStorage" => StorageType::I8,
            "ByteStorage" => StorageType::U8,
            "BoolStorage" => StorageType::Bool,
            _ => return None,
        })
    }

    pub fn size(self) -> usize {
        match self {
            StorageType::F64 | StorageType::I64 => 8,
            StorageType::F32 | StorageType::I32 => 4,
            StorageType::F16 | StorageType::BF16 | StorageType::I16 => 2,
            StorageType::I8 | StorageType::U8 | StorageType::Bool => 1,
        }
    }
}

/// A storage named by a persistent id: the zip entry `<prefix>/data/<key>`.
#[derive(Clone, Debug, PartialEq)]
pub struct Storage {
    pub kind: StorageType,
    pub key: String,
    /// Elements in the storage.
    pub numel: u64,
}

/// A tensor view on a storage, as `_rebuild_tensor_v2` describes it.
#[derive(Clone, Debug, PartialEq)]
pub struct TensorRef {
    pub storage: Storage,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

/// The globals a state dict needs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Global {
    OrderedDict,
    RebuildTensor,
    RebuildParameter,
    Storage(StorageType),
}

fn global(module: &str, name: &str) -> Option<Global> {
    Some(match (module, name) {
        ("collections", "OrderedDict") => Global::OrderedDict,
        ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensor,
        ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
        ("torch", storage) => Global::Storage(StorageType::from_class(storage)?),
        _ => return None,
    })
}

type Dict = Rc<RefCell<Vec<(Value, Value)>>>;

#[derive(Clone, Debug)]
pub enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(Rc<str>),
    Tuple(Rc<Vec<Value>>),
    List(Rc<RefCell<Vec<Value>>>),
    Dict(Dict),
    Global(Global),
    Storage(Storage),
    Tensor(Rc<TensorRef>),
    Mark,
}

impl Value {
    /// What kind of value this is, for errors (never the value itself: it may be huge).
    fn kind(&self) -> &'static str {
        match self {
            Value::None => "None",
            Value::Bool(_) => "a bool",
            Value::Int(_) => "an integer",
            Value::Float(_) => "a float",
            Value::Str(_) => "a string",
            Value::Tuple(_) => "a tuple",
            Value::List(_) => "a list",
            Value::Dict(_) => "a dict",
            Value::Global(_) => "a global",
            Value::Storage(_) => "a storage",
            Value::Tensor(_) => "a tensor",
            Value::Mark => "a mark",
        }
    }
}

/// What went wrong, said of the pickle.
pub type PickleError = String;

struct Reader<'a> {
    bytes: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], PickleError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.bytes.len());
        let end = end.ok_or_else(|| format!("truncated at byte {} (wanted {n} more)", self.pos))?;
        let out = &self.bytes[self.pos..end];
        self.pos = end;
        Ok(out)
    }

    fn u8(&mut self) -> Result<u8, PickleError> {
        Ok(self.take(1)?[0])
    }

    fn u32(&mut self) -> Result<u32, PickleError> {
        Ok(u32::from_le_bytes(self.take(4)?.try_into().expect("4 bytes")))
    }

    fn line(&mut self) -> Result<&'a str, PickleError> {
        let rest = &self.bytes[self.pos..];
        let len = rest.iter().position(|&b| b == b'\n').ok_or("unterminated GLOBAL")?;
        let line = std::str::from_utf8(&rest[..len]).map_err(|_| "GLOBAL name is not UTF-8".to_string())?;
        self.pos += len + 1;
        Ok(line)
    }

    fn string(&mut self, len: usize) -> Result<Value, PickleError> {
        let raw = self.take(len)?;
        let text = std::str::from_utf8(raw).map_err(|_| "a string is not UTF-8".to_string())?;
        Ok(Value::Str(text.into()))
    }
}

/// Parses a state-dict pickle into a value; refuses any global outside the allow-list.
pub fn unpickle(bytes: &[u8]) -> Result<Value, PickleError> {
    let mut r = Reader { bytes, pos: 0 };
    let mut stack: Vec<Value> = Vec::new();
    let mut memo: std::collections::HashMap<u32, Value> = std::collections::HashMap::new();
    let pop = |stack: &mut Vec<Value>| stack.pop().ok_or_else(|| "stack underflow".to_string());
    let pop_mark = |stack: &mut Vec<Value>| -> Result<Vec<Value>, PickleError> {
        let at = stack.iter().rposition(|v| matches!(v, Value::Mark)).ok_or("no MARK on the stack")?;
        let items = stack.split_off(at + 1);
        stack.pop();
        Ok(items)
    };
    loop {
        let at = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                let version = r.u8()?; // PROTO
                if version > 5 {
                    return Err(format!("pickle protocol {version} is not supported"));
                }
            }
            0x95 => {
                r.take(8)?; // FRAME: a length hint
            }
            b'.' => return pop(&mut stack), // STOP
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Value::Global(allowed(module, name)?));
            }
            0x93 => {
                // STACK_GLOBAL
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => stack.push(Value::Global(allowed(&m, &n)?)),
                    _ => return Err("STACK_GLOBAL without two strings".into()),
                }
            }
            b'q' => {
                let id = r.u8()? as u32; // BINPUT
                memo.insert(id, stack.last().cloned().ok_or("BINPUT on an empty stack")?);
            }
            b'r' => {
                let id = r.u32()?; // LONG_BINPUT
                memo.insert(id, stack.last().cloned().ok_or("LONG_BINPUT on an empty stack")?);
            }
            0x94 => {
                let id = memo.len() as u32; // MEMOIZE
                memo.insert(id, stack.last().cloned().ok_or("MEMOIZE on an empty stack")?);
            }
            b'h' | b'j' => {
                let id = if op == b'h' { r.u8()? as u32 } else { r.u32()? }; // BINGET, LONG_BINGET
                stack.push(memo.get(&id).cloned().ok_or_else(|| format!("memo entry {id} was never stored"))?);
            }
            b'K' => stack.push(Value::Int(r.u8()? as i64)), // BININT1
            b'M' => stack.push(Value::Int(u16::from_le_bytes(r.take(2)?.try_into().expect("2")) as i64)),
            b'J' => stack.push(Value::Int(i32::from_le_bytes(r.take(4)?.try_into().expect("4")) as i64)),
            0x8a => {
                // LONG1: a little-endian two's-complement integer of n bytes
                let n = r.u8()? as usize;
                let raw = r.take(n)?;
                if n > 8 {
                    return Err(format!("an integer of {n} bytes at byte {at}"));
                }
                let mut buf = if raw.last().is_some_and(|b| b & 0x80 != 0) { [0xff; 8] } else { [0; 8] };
                buf[..n].copy_from_slice(raw);
                stack.push(Value::Int(i64::from_le_bytes(buf)));
            }
            b'G' => stack.push(Value::Float(f64::from_be_bytes(r.take(8)?.try_into().expect("8")))), // BINFLOAT
            b'X' => {
                let len = r.u32()? as usize; // BINUNICODE
                stack.push(r.string(len)?);
            }
            0x8c => {
                let len = r.u8()? as usize; // SHORT_BINUNICODE
                stack.push(r.string(len)?);
            }
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'(' => stack.push(Value::Mark),
            b')' => stack.push(Value::Tuple(Rc::new(Vec::new()))),
            b't' => {
                let items = pop_mark(&mut stack)?;
                stack.push(Value::Tuple(Rc::new(items)));
            }
            0x85..=0x87 => {
                let n = (op - 0x84) as usize; // TUPLE1..3
                if stack.len() < n {
                    return Err("stack underflow".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(Rc::new(items)));
            }
            b'}' => stack.push(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
            b']' => stack.push(Value::List(Rc::new(RefCell::new(Vec::new())))),
            b'a' | b'e' => {
                let items = if op == b'a' { vec![pop(&mut stack)?] } else { pop_mark(&mut stack)? };
                match stack.last() {
                    Some(Value::List(list)) => list.borrow_mut().extend(items),
                    _ => return Err("APPEND to something that is not a list".into()),
                }
            }
            b's' | b'u' => {
                let items = if op == b's' {
                    let value = pop(&mut stack)?;
                    vec![pop(&mut stack)?, value]
                } else {
                    pop_mark(&mut stack)?
                };
                if items.len() % 2 != 0 {
                    return Err("SETITEMS with an odd number of items".into());
                }
                match stack.last() {
                    Some(Value::Dict(dict)) => {
                        let mut it = items.into_iter();
                        while let (Some(k), Some(v)) = (it.next(), it.next()) {
                            dict.borrow_mut().push((k, v));
                        }
                    }
                    _ => return Err("SETITEM on something that is not a dict".into()),
                }
            }
            b'Q' => {
                // BINPERSID: ('storage', storage type, key, location, numel)
                let id = pop(&mut stack)?;
                stack.push(Value::Storage(storage(&id)?));
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let callable = pop(&mut stack)?;
                stack.push(reduce(callable, args)?);
            }
            b'b' => {
                // BUILD: torch sets the state dict's `_metadata` attribute; attributes are not
                // items, so the state is dropped.
                let _state = pop(&mut stack)?;
                if !matches!(stack.last(), Some(Value::Dict(_))) {
                    return Err("BUILD on something that is not a dict".into());
                }
            }
            other => return Err(format!("opcode 0x{other:02x} at byte {at} is not allowed in a state dict")),
        }
    }
}

fn allowed(module: &str, name: &str) -> Result<Global, PickleError> {
    global(module, name).ok_or_else(|| format!("refused global `{module}.{name}`: a state dict needs only tensors"))
}

fn int(v: &Value, what: &str) -> Result<u64, PickleError> {
    match v {
        Value::Int(i) if *i >= 0 => Ok(*i as u64),
        Value::Int(i) => Err(format!("{what} is negative ({i})")),
        other => Err(format!("{what} is {}, not an integer", other.kind())),
    }
}

fn ints(v: &Value, what: &str) -> Result<Vec<u64>, PickleError> {
    match v {
        Value::Tuple(items) => items.iter().map(|i| int(i, what)).collect(),
        other => Err(format!("{what} is {}, not a tuple", other.kind())),
    }
}

fn storage(id: &Value) -> Result<Storage, PickleError> {
    let Value::Tuple(parts) = id else { return Err(format!("a persistent id is {}, not a tuple", id.kind())) };
    match parts.as_slice() {
        [Value::Str(tag), Value::Global(Global::Storage(kind)), Value::Str(key), Value::Str(_location), numel]
            if &**tag == "storage" =>
        {
            if key.contains(['/', '\\']) || key.contains("..") {
                return Err(format!("storage key `{key}` is not a plain name"));
            }
            Ok(Storage { kind: *kind, key: key.to_string(), numel: int(numel, "a storage size")? })
        }
        _ => Err("a persistent id is not a torch storage ('storage', type, key, location, size)".into()),
    }
}

fn reduce(callable: Value, args: Value) -> Result<Value, PickleError> {
    let Value::Tuple(args) = args else { return Err("REDUCE arguments are not a tuple".into()) };
    match callable {
        Value::Global(Global::OrderedDict) if args.is_empty() => Ok(Value::Dict(Rc::new(RefCell::new(Vec::new())))),
        Value::Global(Global::RebuildTensor) => match args.as_slice() {
            [Value::Storage(storage), offset, shape, stride, ..] => {
                let shape = ints(shape, "a tensor size")?;
                let stride = ints(stride, "a tensor stride")?;
                if shape.len() != stride.len() {
                    return Err(format!("a tensor has {} sizes but {} strides", shape.len(), stride.len()));
                }
                let offset = int(offset, "a storage offset")?;
                Ok(Value::Tensor(Rc::new(TensorRef { storage: storage.clone(), offset, shape, stride })))
            }
            _ => Err("_rebuild_tensor_v2 without (storage, offset, size, stride, …)".into()),
        },
        Value::Global(Global::RebuildParameter) => match args.first() {
            Some(Value::Tensor(t)) => Ok(Value::Tensor(t.clone())),
            _ => Err("_rebuild_parameter without a tensor".into()),
        },
        Value::Global(g) => Err(format!("refused call of {g:?} with these arguments")),
        other => Err(format!("refused a call of {}", other.kind())),
    }
}

/// The (name, tensor) entries of a state dict, in file order. Non-tensor entries are refused.
pub fn state_dict(value: &Value) -> Result<Vec<(String, Rc<TensorRef>)>, PickleError> {
    let Value::Dict(dict) = value else { return Err("the pickle does not hold a dict of tensors".into()) };
    dict.borrow()
        .iter()
        .map(|(k, v)| match (k, v) {
            (Value::Str(name), Value::Tensor(t)) => Ok((name.to_string(), t.clone())),
            (Value::Str(name), other) => Err(format!("entry `{name}` is {}, not a tensor", other.kind())),
            (key, _) => Err(format!("a key is {}, not a string", key.kind())),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// 40 rounds of "a tuple of the last value twice": 2⁴⁰ leaves if memo entries were
    /// copied, a few hundred bytes here because they are shared.
    #[test]
    fn memo_sharing_defuses_a_doubling_pickle() {
        let mut bytes = vec![0x80, 2, b')', b'q', 0];
        for k in 0..40u8 {
            bytes.extend([b'h', k, b'h', k, 0x86, b'q', k + 1]);
        }
        bytes.push(b'.');
        let value = unpickle(&bytes).unwrap();
        assert!(matches!(value, Value::Tuple(_)));
        assert!(state_dict(&value).unwrap_err().contains("not hold a dict"));
    }

    #[test]
    fn globals_outside_the_allow_list_are_refused_by_name() {
        let e = unpickle(b"\x80\x02cposix\nsystem\n.").unwrap_err();
        assert!(e.contains("refused global `posix.system`"), "{e}");
        let e = unpickle(b"\x80\x02}.").map(|v| state_dict(&v).map(|d| d.len()));
        assert_eq!(e.unwrap().unwrap(), 0, "an empty dict is an empty state dict");
        assert!(unpickle(b"\x80\x02(").unwrap_err().contains("truncated"));
    }
}
