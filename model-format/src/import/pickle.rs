//! A restricted unpickler for PyTorch state_dicts.
//!
//! It interprets the opcodes that `torch.save` emits, builds plain values, and resolves only an
//! allowlist of callables (`OrderedDict`, `_rebuild_tensor_v2`, `_rebuild_parameter`); any other
//! `REDUCE` is refused, so loading a hostile `.pth` never runs code. Every count and length is
//! bounded by the input.

use std::collections::HashMap;

/// A value on the unpickler's stack.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Value {
    None,
    Bool(bool),
    Int(i64),
    Float(f64),
    Str(String),
    Tuple(Vec<Value>),
    List(Vec<Value>),
    Dict(Vec<(Value, Value)>),
    /// A `module.name` reference; only resolved when called through the allowlist.
    Global(String, String),
    /// A persistent reference to a storage in the archive.
    Storage {
        /// `FloatStorage`, `DoubleStorage`, ...
        kind: String,
        /// Entry name under `data/`.
        key: String,
    },
    Tensor(TensorRef),
}

/// A tensor as `_rebuild_tensor_v2` describes it: a strided view into a storage.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct TensorRef {
    pub kind: String,
    pub key: String,
    pub offset: u64,
    pub shape: Vec<u64>,
    pub stride: Vec<u64>,
}

const MAX_OPS: usize = 10_000_000;
const MAX_STACK: usize = 1_000_000;

struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], String> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|&e| e <= self.data.len())
            .ok_or_else(|| format!("pickle truncated at byte {}", self.pos))?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> Result<u8, String> {
        Ok(self.take(1)?[0])
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], String> {
        let s = self.take(N)?;
        let mut a = [0; N];
        a.copy_from_slice(s);
        Ok(a)
    }
    fn len(&mut self, width: usize) -> Result<usize, String> {
        let n = match width {
            1 => u64::from(self.u8()?),
            4 => u64::from(u32::from_le_bytes(self.array()?)),
            _ => u64::from_le_bytes(self.array()?),
        };
        usize::try_from(n).map_err(|_| "length overflows".to_string())
    }
    fn str(&mut self, n: usize) -> Result<String, String> {
        let s = self.take(n)?;
        std::str::from_utf8(s)
            .map(str::to_string)
            .map_err(|e| format!("invalid UTF-8 in a pickle string: {e}"))
    }
    fn line(&mut self) -> Result<String, String> {
        let rest = &self.data[self.pos..];
        let n = rest
            .iter()
            .position(|&b| b == b'\n')
            .ok_or("unterminated GLOBAL")?;
        let s = self.str(n)?;
        self.pos += 1;
        Ok(s)
    }
}

/// Runs the pickle program and returns the value it stops with.
pub(crate) fn unpickle(data: &[u8]) -> Result<Value, String> {
    let mut r = Reader { data, pos: 0 };
    let mut stack: Vec<Value> = Vec::new();
    let mut marks: Vec<usize> = Vec::new();
    let mut memo: HashMap<u32, Value> = HashMap::new();
    for _ in 0..MAX_OPS {
        if stack.len() > MAX_STACK {
            return Err("pickle stack too deep".into());
        }
        let at = r.pos;
        let op = r.u8()?;
        match op {
            0x80 => {
                let proto = r.u8()?;
                if proto > 5 {
                    return Err(format!("unsupported pickle protocol {proto}"));
                }
            }
            0x95 => {
                r.take(8)?; // FRAME: a hint only
            }
            b'}' => stack.push(Value::Dict(Vec::new())),
            b']' => stack.push(Value::List(Vec::new())),
            b')' => stack.push(Value::Tuple(Vec::new())),
            b'N' => stack.push(Value::None),
            0x88 => stack.push(Value::Bool(true)),
            0x89 => stack.push(Value::Bool(false)),
            b'(' => marks.push(stack.len()),
            b'q' => {
                let i = u32::from(r.u8()?);
                memo.insert(i, top(&stack)?.clone());
            }
            b'r' => {
                let i = u32::from_le_bytes(r.array()?);
                memo.insert(i, top(&stack)?.clone());
            }
            0x94 => {
                let i = u32::try_from(memo.len()).map_err(|_| "memo overflow")?;
                memo.insert(i, top(&stack)?.clone());
            }
            b'h' | b'j' => {
                let i = if op == b'h' {
                    u32::from(r.u8()?)
                } else {
                    u32::from_le_bytes(r.array()?)
                };
                let v = memo.get(&i).ok_or(format!("memo key {i} not set"))?;
                stack.push(v.clone());
            }
            b'X' | 0x8c | 0x8d => {
                let width = match op {
                    0x8c => 1,
                    b'X' => 4,
                    _ => 8,
                };
                let n = r.len(width)?;
                stack.push(Value::Str(r.str(n)?));
            }
            b'J' => stack.push(Value::Int(i64::from(i32::from_le_bytes(r.array()?)))),
            b'K' => stack.push(Value::Int(i64::from(r.u8()?))),
            b'M' => stack.push(Value::Int(i64::from(u16::from_le_bytes(r.array()?)))),
            0x8a => {
                let n = usize::from(r.u8()?);
                if n > 8 {
                    return Err(format!("LONG1 of {n} bytes does not fit an i64"));
                }
                let b = r.take(n)?;
                let mut v: i64 = 0;
                for (i, &byte) in b.iter().enumerate() {
                    v |= i64::from(byte) << (8 * i);
                }
                if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                    v -= 1i64 << (8 * n); // two's complement sign
                }
                stack.push(Value::Int(v));
            }
            b'G' => stack.push(Value::Float(f64::from_be_bytes(r.array()?))),
            b'c' => {
                let module = r.line()?;
                let name = r.line()?;
                stack.push(Value::Global(module, name));
            }
            0x93 => {
                let name = pop(&mut stack)?;
                let module = pop(&mut stack)?;
                match (module, name) {
                    (Value::Str(m), Value::Str(n)) => stack.push(Value::Global(m, n)),
                    _ => return Err("STACK_GLOBAL needs two strings".into()),
                }
            }
            b't' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                stack.push(Value::Tuple(items));
            }
            0x85..=0x87 => {
                let n = usize::from(op - 0x84);
                if stack.len() < n {
                    return Err("TUPLE on a short stack".into());
                }
                let items = stack.split_off(stack.len() - n);
                stack.push(Value::Tuple(items));
            }
            b'Q' => {
                let pid = pop(&mut stack)?;
                stack.push(persistent_load(pid)?);
            }
            b'R' => {
                let args = pop(&mut stack)?;
                let callable = pop(&mut stack)?;
                stack.push(reduce(callable, args)?);
            }
            b's' => {
                let v = pop(&mut stack)?;
                let k = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::Dict(d)) => d.push((k, v)),
                    _ => return Err("SETITEM on a non-dict".into()),
                }
            }
            b'u' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                if items.len() % 2 != 0 {
                    return Err("SETITEMS with an odd number of items".into());
                }
                let Some(Value::Dict(d)) = stack.last_mut() else {
                    return Err("SETITEMS on a non-dict".into());
                };
                let mut it = items.into_iter();
                while let (Some(k), Some(v)) = (it.next(), it.next()) {
                    d.push((k, v));
                }
            }
            b'a' => {
                let v = pop(&mut stack)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.push(v),
                    _ => return Err("APPEND on a non-list".into()),
                }
            }
            b'e' => {
                let items = pop_mark(&mut stack, &mut marks)?;
                match stack.last_mut() {
                    Some(Value::List(l)) => l.extend(items),
                    _ => return Err("APPENDS on a non-list".into()),
                }
            }
            b'b' => {
                // BUILD sets attributes such as an OrderedDict's `_metadata`; not needed here
                pop(&mut stack)?;
                top(&stack)?;
            }
            b'.' => return pop(&mut stack),
            other => {
                return Err(format!(
                    "unsupported pickle opcode 0x{other:02x} at byte {at}"
                ));
            }
        }
    }
    Err("pickle program too long".into())
}

fn top(stack: &[Value]) -> Result<&Value, String> {
    stack
        .last()
        .ok_or_else(|| "pickle stack underflow".to_string())
}

fn pop(stack: &mut Vec<Value>) -> Result<Value, String> {
    stack
        .pop()
        .ok_or_else(|| "pickle stack underflow".to_string())
}

fn pop_mark(stack: &mut Vec<Value>, marks: &mut Vec<usize>) -> Result<Vec<Value>, String> {
    let m = marks.pop().ok_or("no MARK on the stack")?;
    if m > stack.len() {
        return Err("MARK above the stack".into());
    }
    Ok(stack.split_off(m))
}

fn persistent_load(pid: Value) -> Result<Value, String> {
    match pid {
        Value::Tuple(t) => match t.as_slice() {
            [
                Value::Str(tag),
                Value::Global(module, kind),
                Value::Str(key),
                _location,
                _numel,
            ] if tag == "storage" && module == "torch" => Ok(Value::Storage {
                kind: kind.clone(),
                key: key.clone(),
            }),
            _ => Err(format!("unsupported persistent id {t:?}")),
        },
        other => Err(format!("unsupported persistent id {other:?}")),
    }
}

fn ints(v: &Value, what: &str) -> Result<Vec<u64>, String> {
    match v {
        Value::Tuple(items) => items
            .iter()
            .map(|i| match i {
                Value::Int(n) => u64::try_from(*n).map_err(|_| format!("negative {what}")),
                _ => Err(format!("{what} must hold integers")),
            })
            .collect(),
        _ => Err(format!("{what} must be a tuple")),
    }
}

fn reduce(callable: Value, args: Value) -> Result<Value, String> {
    let Value::Global(module, name) = callable else {
        return Err("REDUCE on a non-callable".into());
    };
    let Value::Tuple(args) = args else {
        return Err("REDUCE arguments must be a tuple".into());
    };
    match (module.as_str(), name.as_str()) {
        ("collections", "OrderedDict") if args.is_empty() => Ok(Value::Dict(Vec::new())),
        ("torch._utils", "_rebuild_tensor_v2") => match args.as_slice() {
            [
                Value::Storage { kind, key },
                Value::Int(offset),
                size,
                stride,
                ..,
            ] => Ok(Value::Tensor(TensorRef {
                kind: kind.clone(),
                key: key.clone(),
                offset: u64::try_from(*offset).map_err(|_| "negative storage offset")?,
                shape: ints(size, "tensor size")?,
                stride: ints(stride, "tensor stride")?,
            })),
            _ => Err("malformed _rebuild_tensor_v2 arguments".into()),
        },
        ("torch._utils", "_rebuild_parameter") => match args.into_iter().next() {
            Some(t @ Value::Tensor(_)) => Ok(t),
            _ => Err("malformed _rebuild_parameter arguments".into()),
        },
        _ => Err(format!(
            "refusing to call `{module}.{name}`: only plain tensor state_dicts are read"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn refuses_arbitrary_callables() {
        // pickle of os.system("true") in protocol 2
        let evil = b"\x80\x02cos\nsystem\nq\x00X\x04\x00\x00\x00trueq\x01\x85q\x02Rq\x03.";
        let err = unpickle(evil).unwrap_err();
        assert!(err.contains("refusing to call `os.system`"), "{err}");
    }

    #[test]
    fn reads_nested_containers_and_ints() {
        // {"a": (1, -2, 300, 70000), "b": [True, None]} written by protocol 2
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01(K\x01J\xfe\xff\xff\xffM,\x01J\x70\x11\x01\x00tq\x02X\x01\x00\x00\x00bq\x03]q\x04(\x88Neu.";
        let v = unpickle(p).unwrap();
        let Value::Dict(d) = v else { panic!("{v:?}") };
        assert_eq!(d[0].0, Value::Str("a".into()));
        assert_eq!(
            d[0].1,
            Value::Tuple(vec![
                Value::Int(1),
                Value::Int(-2),
                Value::Int(300),
                Value::Int(70000)
            ])
        );
        assert_eq!(d[1].1, Value::List(vec![Value::Bool(true), Value::None]));
    }

    #[test]
    fn truncated_and_garbage_inputs_are_errors() {
        let p = b"\x80\x02}q\x00(X\x01\x00\x00\x00aq\x01K\x01u.";
        assert!(unpickle(p).is_ok());
        for cut in 0..p.len() {
            assert!(unpickle(&p[..cut]).is_err(), "cut at {cut}");
        }
        assert!(unpickle(b"\xff").is_err());
        assert!(unpickle(b"h\x05.").is_err());
    }
}
