//! A small RON parser that keeps the byte span of every value, field name and
//! struct name, and a serde `Deserializer` over the spanned tree. `ron` itself
//! forgets positions once a value is parsed; recipe errors must point at the
//! line and column of the offending field, so the recipe is parsed here and
//! node parameters are deserialized from the spanned tree: a type error
//! raised while deserializing a value carries that value's span.

use serde::de::{self, DeserializeSeed, Visitor};
use std::fmt;

/// Byte offsets `[start, end)` into the recipe text.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub struct Span {
    pub start: usize,
    pub end: usize,
}

impl Span {
    pub fn new(start: usize, end: usize) -> Self {
        Self { start, end }
    }
}

/// 1-based line and column (in characters) of byte `offset` in `src`.
pub fn line_col(src: &str, offset: usize) -> (usize, usize) {
    let offset = offset.min(src.len());
    let before = &src[..offset];
    let line = before.matches('\n').count() + 1;
    let line_start = before.rfind('\n').map(|i| i + 1).unwrap_or(0);
    (line, before[line_start..].chars().count() + 1)
}

/// A named field of a struct value.
#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub name: String,
    pub name_span: Span,
    pub value: Sv,
}

/// A RON value.
#[derive(Clone, Debug, PartialEq)]
pub enum Val {
    Unit,
    Bool(bool),
    Int(i128),
    Float(f64),
    Str(String),
    Char(char),
    List(Vec<Sv>),
    Map(Vec<(Sv, Sv)>),
    /// `Name(a: 1, b: 2)` or `(a: 1)`.
    Struct {
        name: Option<(String, Span)>,
        fields: Vec<Field>,
    },
    /// `Name(1, 2)`, `Name()` or `(1, 2)`.
    Tuple {
        name: Option<(String, Span)>,
        items: Vec<Sv>,
    },
    /// A bare identifier: a unit struct or enum variant, e.g. `Ward`.
    Ident(String),
    Some(Box<Sv>),
    None,
}

/// A spanned RON value.
#[derive(Clone, Debug, PartialEq)]
pub struct Sv {
    pub val: Val,
    pub span: Span,
}

impl Sv {
    pub fn new(val: Val, span: Span) -> Self {
        Self { val, span }
    }
    /// The struct (or tuple, or bare identifier) name, if any.
    pub fn struct_name(&self) -> Option<(&str, Span)> {
        match &self.val {
            Val::Struct { name: Some((n, s)), .. } | Val::Tuple { name: Some((n, s)), .. } => Some((n, *s)),
            Val::Ident(n) => Some((n, self.span)),
            _ => None,
        }
    }
    /// Struct fields (empty for a unit or empty tuple struct).
    pub fn fields(&self) -> Option<&[Field]> {
        match &self.val {
            Val::Struct { fields, .. } => Some(fields),
            Val::Tuple { items, .. } if items.is_empty() => Some(&[]),
            Val::Ident(_) | Val::Unit => Some(&[]),
            _ => None,
        }
    }
    pub fn field(&self, name: &str) -> Option<&Field> {
        self.fields()?.iter().find(|f| f.name == name)
    }
    pub fn as_str(&self) -> Option<&str> {
        match &self.val {
            Val::Str(s) => Some(s),
            _ => None,
        }
    }
    /// A short description of the value's shape for messages.
    pub fn describe(&self) -> &'static str {
        match &self.val {
            Val::Unit => "`()`",
            Val::Bool(_) => "a boolean",
            Val::Int(_) => "an integer",
            Val::Float(_) => "a float",
            Val::Str(_) => "a string",
            Val::Char(_) => "a char",
            Val::List(_) => "a list",
            Val::Map(_) => "a map",
            Val::Struct { .. } => "a struct",
            Val::Tuple { .. } => "a tuple",
            Val::Ident(_) => "an identifier",
            Val::Some(_) => "`Some(..)`",
            Val::None => "`None`",
        }
    }
}

/// A syntax error or a deserialization error, with the span it concerns.
#[derive(Clone, Debug, PartialEq)]
pub struct SpanError {
    pub message: String,
    pub span: Option<Span>,
}

impl fmt::Display for SpanError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for SpanError {}

impl de::Error for SpanError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        Self { message: msg.to_string(), span: None }
    }
}

impl SpanError {
    fn at(message: impl Into<String>, span: Span) -> Self {
        Self { message: message.into(), span: Some(span) }
    }
}

/// Parses a whole RON document into a spanned value.
pub fn parse(src: &str) -> Result<Sv, SpanError> {
    let mut p = Parser { src, b: src.as_bytes(), pos: 0 };
    p.skip_ws()?;
    let v = p.value(0)?;
    p.skip_ws()?;
    if p.pos < p.b.len() {
        return Err(p.err("unexpected text after the value"));
    }
    Ok(v)
}

struct Parser<'a> {
    src: &'a str,
    b: &'a [u8],
    pos: usize,
}

const MAX_DEPTH: usize = 128;

impl Parser<'_> {
    fn err(&self, msg: &str) -> SpanError {
        let end = (self.pos + 1).min(self.b.len()).max(self.pos);
        SpanError::at(msg, Span::new(self.pos, end))
    }

    fn peek(&self) -> Option<u8> {
        self.b.get(self.pos).copied()
    }

    fn skip_ws(&mut self) -> Result<(), SpanError> {
        loop {
            match self.peek() {
                Some(c) if c.is_ascii_whitespace() => self.pos += 1,
                Some(b'/') if self.b.get(self.pos + 1) == Some(&b'/') => {
                    while let Some(c) = self.peek() {
                        if c == b'\n' {
                            break;
                        }
                        self.pos += 1;
                    }
                }
                Some(b'/') if self.b.get(self.pos + 1) == Some(&b'*') => {
                    let start = self.pos;
                    self.pos += 2;
                    let mut depth = 1;
                    while depth > 0 {
                        match (self.peek(), self.b.get(self.pos + 1)) {
                            (None, _) => {
                                return Err(SpanError::at("unterminated block comment", Span::new(start, start + 2)))
                            }
                            (Some(b'*'), Some(b'/')) => {
                                depth -= 1;
                                self.pos += 2;
                            }
                            (Some(b'/'), Some(b'*')) => {
                                depth += 1;
                                self.pos += 2;
                            }
                            _ => self.pos += 1,
                        }
                    }
                }
                _ => return Ok(()),
            }
        }
    }

    fn eat(&mut self, c: u8) -> Result<bool, SpanError> {
        self.skip_ws()?;
        if self.peek() == Some(c) {
            self.pos += 1;
            Ok(true)
        } else {
            Ok(false)
        }
    }

    fn ident(&mut self) -> Option<(String, Span)> {
        let start = self.pos;
        match self.peek() {
            Some(c) if c.is_ascii_alphabetic() || c == b'_' => {}
            _ => return None,
        }
        while matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == b'_') {
            self.pos += 1;
        }
        Some((self.src[start..self.pos].to_string(), Span::new(start, self.pos)))
    }

    fn value(&mut self, depth: usize) -> Result<Sv, SpanError> {
        if depth > MAX_DEPTH {
            return Err(self.err("nesting too deep"));
        }
        self.skip_ws()?;
        let start = self.pos;
        let c = self.peek().ok_or_else(|| self.err("unexpected end of file, expected a value"))?;
        let val = match c {
            b'"' => Val::Str(self.string()?),
            b'r' if matches!(self.b.get(self.pos + 1), Some(b'"') | Some(b'#')) => Val::Str(self.raw_string()?),
            b'\'' => self.char_lit()?,
            b'[' => {
                self.pos += 1;
                let mut items = Vec::new();
                loop {
                    if self.eat(b']')? {
                        break;
                    }
                    items.push(self.value(depth + 1)?);
                    if !self.eat(b',')? {
                        if self.eat(b']')? {
                            break;
                        }
                        return Err(self.err("expected `,` or `]`"));
                    }
                }
                Val::List(items)
            }
            b'{' => {
                self.pos += 1;
                let mut entries = Vec::new();
                loop {
                    if self.eat(b'}')? {
                        break;
                    }
                    let k = self.value(depth + 1)?;
                    if !self.eat(b':')? {
                        return Err(self.err("expected `:` after a map key"));
                    }
                    let v = self.value(depth + 1)?;
                    entries.push((k, v));
                    if !self.eat(b',')? {
                        if self.eat(b'}')? {
                            break;
                        }
                        return Err(self.err("expected `,` or `}`"));
                    }
                }
                Val::Map(entries)
            }
            b'(' => self.parens(None, depth)?,
            c if c.is_ascii_digit() || c == b'-' || c == b'+' || c == b'.' => self.number()?,
            _ => {
                let (name, nspan) = self.ident().ok_or_else(|| self.err("expected a value"))?;
                let save = self.pos;
                self.skip_ws()?;
                if self.peek() == Some(b'(') {
                    if name == "Some" {
                        self.pos += 1;
                        let inner = self.value(depth + 1)?;
                        self.eat(b',')?;
                        if !self.eat(b')')? {
                            return Err(self.err("expected `)` after `Some(..`"));
                        }
                        Val::Some(Box::new(inner))
                    } else {
                        self.parens(Some((name, nspan)), depth)?
                    }
                } else {
                    self.pos = save;
                    match name.as_str() {
                        "true" => Val::Bool(true),
                        "false" => Val::Bool(false),
                        "None" => Val::None,
                        "inf" => Val::Float(f64::INFINITY),
                        "NaN" => Val::Float(f64::NAN),
                        _ => Val::Ident(name),
                    }
                }
            }
        };
        Ok(Sv::new(val, Span::new(start, self.pos)))
    }

    /// After an optional name, at `(`: a struct with named fields or a tuple.
    fn parens(&mut self, name: Option<(String, Span)>, depth: usize) -> Result<Val, SpanError> {
        self.pos += 1; // (
        self.skip_ws()?;
        // Named fields if the first item is `ident :` (and not `ident ::`).
        let save = self.pos;
        let named = match self.ident() {
            Some(_) => {
                self.skip_ws()?;
                self.peek() == Some(b':')
            }
            None => false,
        };
        self.pos = save;
        if named {
            let mut fields: Vec<Field> = Vec::new();
            let mut names = std::collections::HashSet::new();
            loop {
                if self.eat(b')')? {
                    break;
                }
                self.skip_ws()?;
                let (fname, fspan) = self.ident().ok_or_else(|| self.err("expected a field name"))?;
                if !names.insert(fname.clone()) {
                    return Err(SpanError::at(format!("duplicate field `{fname}`"), fspan));
                }
                if !self.eat(b':')? {
                    return Err(self.err("expected `:` after a field name"));
                }
                let value = self.value(depth + 1)?;
                fields.push(Field { name: fname, name_span: fspan, value });
                if !self.eat(b',')? {
                    if self.eat(b')')? {
                        break;
                    }
                    return Err(self.err("expected `,` or `)`"));
                }
            }
            Ok(Val::Struct { name, fields })
        } else {
            let mut items = Vec::new();
            loop {
                if self.eat(b')')? {
                    break;
                }
                items.push(self.value(depth + 1)?);
                if !self.eat(b',')? {
                    if self.eat(b')')? {
                        break;
                    }
                    return Err(self.err("expected `,` or `)`"));
                }
            }
            if name.is_none() && items.is_empty() {
                return Ok(Val::Unit);
            }
            Ok(Val::Tuple { name, items })
        }
    }

    fn string(&mut self) -> Result<String, SpanError> {
        let start = self.pos;
        self.pos += 1;
        let mut out = String::new();
        loop {
            let rest = &self.src[self.pos..];
            let mut chars = rest.chars();
            let c = chars.next().ok_or_else(|| SpanError::at("unterminated string", Span::new(start, start + 1)))?;
            self.pos += c.len_utf8();
            match c {
                '"' => return Ok(out),
                '\\' => {
                    let e = self.peek().ok_or_else(|| self.err("unterminated escape"))?;
                    self.pos += 1;
                    match e {
                        b'n' => out.push('\n'),
                        b't' => out.push('\t'),
                        b'r' => out.push('\r'),
                        b'0' => out.push('\0'),
                        b'\\' => out.push('\\'),
                        b'"' => out.push('"'),
                        b'\'' => out.push('\''),
                        b'u' => {
                            if self.peek() != Some(b'{') {
                                return Err(self.err("expected `{` in a unicode escape"));
                            }
                            let close =
                                self.src[self.pos..].find('}').ok_or_else(|| self.err("unterminated escape"))?;
                            let hex = &self.src[self.pos + 1..self.pos + close];
                            let ch = u32::from_str_radix(hex, 16)
                                .ok()
                                .and_then(char::from_u32)
                                .ok_or_else(|| self.err("invalid unicode escape"))?;
                            out.push(ch);
                            self.pos += close + 1;
                        }
                        _ => return Err(SpanError::at("unknown escape", Span::new(self.pos - 2, self.pos))),
                    }
                }
                c => out.push(c),
            }
        }
    }

    fn raw_string(&mut self) -> Result<String, SpanError> {
        let start = self.pos;
        self.pos += 1; // r
        let mut hashes = 0;
        while self.peek() == Some(b'#') {
            hashes += 1;
            self.pos += 1;
        }
        if self.peek() != Some(b'"') {
            return Err(self.err("expected `\"` in a raw string"));
        }
        self.pos += 1;
        let close = format!("\"{}", "#".repeat(hashes));
        let end = self.src[self.pos..]
            .find(&close)
            .ok_or_else(|| SpanError::at("unterminated raw string", Span::new(start, start + 1)))?;
        let s = self.src[self.pos..self.pos + end].to_string();
        self.pos += end + close.len();
        Ok(s)
    }

    fn char_lit(&mut self) -> Result<Val, SpanError> {
        let start = self.pos;
        self.pos += 1;
        let mut chars = self.src[self.pos..].chars();
        let c = match chars.next() {
            Some('\\') => {
                let e = chars.next().ok_or_else(|| self.err("unterminated char"))?;
                self.pos += 1 + e.len_utf8();
                match e {
                    'n' => '\n',
                    't' => '\t',
                    'r' => '\r',
                    '0' => '\0',
                    other => other,
                }
            }
            Some(c) => {
                self.pos += c.len_utf8();
                c
            }
            None => return Err(self.err("unterminated char")),
        };
        if self.peek() != Some(b'\'') {
            return Err(SpanError::at("unterminated char", Span::new(start, self.pos)));
        }
        self.pos += 1;
        Ok(Val::Char(c))
    }

    fn number(&mut self) -> Result<Val, SpanError> {
        let start = self.pos;
        if matches!(self.peek(), Some(b'-') | Some(b'+')) {
            self.pos += 1;
        }
        let neg = self.b[start] == b'-';
        // inf / NaN after a sign
        if let Some((id, _)) = {
            let save = self.pos;
            let r = self.ident();
            if r.is_none() {
                self.pos = save;
            }
            r
        } {
            return match id.as_str() {
                "inf" => Ok(Val::Float(if neg { f64::NEG_INFINITY } else { f64::INFINITY })),
                "NaN" => Ok(Val::Float(f64::NAN)),
                _ => Err(SpanError::at("expected a number", Span::new(start, self.pos))),
            };
        }
        for (prefix, radix) in [(b'x', 16), (b'o', 8), (b'b', 2)] {
            if self.peek() == Some(b'0') && self.b.get(self.pos + 1) == Some(&prefix) {
                self.pos += 2;
                let ds = self.pos;
                while matches!(self.peek(), Some(c) if c.is_ascii_alphanumeric() || c == b'_') {
                    self.pos += 1;
                }
                let digits: String = self.src[ds..self.pos].chars().filter(|&c| c != '_').collect();
                let v = i128::from_str_radix(&digits, radix)
                    .map_err(|_| SpanError::at("invalid integer", Span::new(start, self.pos)))?;
                return Ok(Val::Int(if neg { -v } else { v }));
            }
        }
        let mut float = false;
        while let Some(c) = self.peek() {
            match c {
                b'0'..=b'9' | b'_' => self.pos += 1,
                b'.' | b'e' | b'E' => {
                    float = true;
                    self.pos += 1;
                    if (c == b'e' || c == b'E') && matches!(self.peek(), Some(b'-') | Some(b'+')) {
                        self.pos += 1;
                    }
                }
                _ => break,
            }
        }
        let text: String = self.src[start..self.pos].chars().filter(|&c| c != '_').collect();
        let span = Span::new(start, self.pos);
        if float {
            text.parse::<f64>().map(Val::Float).map_err(|_| SpanError::at("invalid number", span))
        } else {
            text.parse::<i128>().map(Val::Int).map_err(|_| SpanError::at("invalid integer", span))
        }
    }
}

// ---------------------------------------------------------------- serde

/// Deserializes `T` from a spanned value; an error carries the span of the
/// innermost value being deserialized when it was raised.
pub fn from_sv<'de, T: de::Deserialize<'de>>(sv: &'de Sv) -> Result<T, SpanError> {
    T::deserialize(sv)
}

fn with_span<T>(r: Result<T, SpanError>, span: Span) -> Result<T, SpanError> {
    r.map_err(|mut e| {
        e.span.get_or_insert(span);
        e
    })
}

impl<'de> de::Deserializer<'de> for &'de Sv {
    type Error = SpanError;

    fn deserialize_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, SpanError> {
        let r = match &self.val {
            Val::Unit => visitor.visit_unit(),
            Val::Bool(b) => visitor.visit_bool(*b),
            Val::Int(i) => {
                if let Ok(v) = i64::try_from(*i) {
                    visitor.visit_i64(v)
                } else if let Ok(v) = u64::try_from(*i) {
                    visitor.visit_u64(v)
                } else {
                    visitor.visit_i128(*i)
                }
            }
            Val::Float(f) => visitor.visit_f64(*f),
            Val::Str(s) => visitor.visit_borrowed_str(s),
            Val::Char(c) => visitor.visit_char(*c),
            Val::List(items) | Val::Tuple { items, .. } => visitor.visit_seq(Seq { it: items.iter() }),
            Val::Map(entries) => visitor.visit_map(MapAcc { it: entries.iter(), value: None }),
            Val::Struct { fields, .. } => visitor.visit_map(FieldsAcc { it: fields.iter(), value: None }),
            Val::Ident(s) => visitor.visit_borrowed_str(s),
            Val::Some(inner) => visitor.visit_some(&**inner),
            Val::None => visitor.visit_none(),
        };
        with_span(r, self.span)
    }

    fn deserialize_option<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, SpanError> {
        let r = match &self.val {
            Val::None => visitor.visit_none(),
            Val::Some(inner) => visitor.visit_some(&**inner),
            _ => visitor.visit_some(self),
        };
        with_span(r, self.span)
    }

    fn deserialize_unit<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, SpanError> {
        match &self.val {
            Val::Unit => visitor.visit_unit(),
            _ => Err(SpanError::at(format!("expected `()`, found {}", self.describe()), self.span)),
        }
    }

    fn deserialize_unit_struct<V: Visitor<'de>>(self, name: &'static str, visitor: V) -> Result<V::Value, SpanError> {
        match &self.val {
            Val::Unit => visitor.visit_unit(),
            Val::Ident(n) if n == name => visitor.visit_unit(),
            _ => Err(SpanError::at(format!("expected `{name}`, found {}", self.describe()), self.span)),
        }
    }

    fn deserialize_newtype_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        visitor: V,
    ) -> Result<V::Value, SpanError> {
        let r = match &self.val {
            Val::Tuple { name: Some((n, _)), items } if n == name && items.len() == 1 => {
                visitor.visit_newtype_struct(&items[0])
            }
            _ => visitor.visit_newtype_struct(self),
        };
        with_span(r, self.span)
    }

    fn deserialize_struct<V: Visitor<'de>>(
        self,
        name: &'static str,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, SpanError> {
        // Struct names are optional and not checked: recipe authors need not
        // know the Rust type names of nested parameter structs.
        let r = match &self.val {
            Val::Struct { fields, .. } => visitor.visit_map(FieldsAcc { it: fields.iter(), value: None }),
            Val::Unit | Val::Tuple { .. } if self.fields().is_some() => {
                visitor.visit_map(FieldsAcc { it: [].iter(), value: None })
            }
            Val::Map(entries) => visitor.visit_map(MapAcc { it: entries.iter(), value: None }),
            _ => return Err(SpanError::at(format!("expected struct `{name}`, found {}", self.describe()), self.span)),
        };
        with_span(r, self.span)
    }

    fn deserialize_enum<V: Visitor<'de>>(
        self,
        _name: &'static str,
        _variants: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, SpanError> {
        let r = match &self.val {
            Val::Ident(_) | Val::Str(_) | Val::Struct { name: Some(_), .. } | Val::Tuple { name: Some(_), .. } => {
                visitor.visit_enum(Enum { sv: self })
            }
            _ => return Err(SpanError::at(format!("expected an enum variant, found {}", self.describe()), self.span)),
        };
        with_span(r, self.span)
    }

    fn deserialize_ignored_any<V: Visitor<'de>>(self, visitor: V) -> Result<V::Value, SpanError> {
        visitor.visit_unit()
    }

    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string
        bytes byte_buf seq tuple tuple_struct map identifier
    }
}

struct Seq<'de> {
    it: std::slice::Iter<'de, Sv>,
}

impl<'de> de::SeqAccess<'de> for Seq<'de> {
    type Error = SpanError;
    fn next_element_seed<T: DeserializeSeed<'de>>(&mut self, seed: T) -> Result<Option<T::Value>, SpanError> {
        match self.it.next() {
            Some(sv) => with_span(seed.deserialize(sv), sv.span).map(Some),
            None => Ok(None),
        }
    }
    fn size_hint(&self) -> Option<usize> {
        Some(self.it.len())
    }
}

struct MapAcc<'de> {
    it: std::slice::Iter<'de, (Sv, Sv)>,
    value: Option<&'de Sv>,
}

impl<'de> de::MapAccess<'de> for MapAcc<'de> {
    type Error = SpanError;
    fn next_key_seed<K: DeserializeSeed<'de>>(&mut self, seed: K) -> Result<Option<K::Value>, SpanError> {
        match self.it.next() {
            Some((k, v)) => {
                self.value = Some(v);
                with_span(seed.deserialize(k), k.span).map(Some)
            }
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, SpanError> {
        let v = self.value.take().expect("value after key");
        with_span(seed.deserialize(v), v.span)
    }
}

struct FieldsAcc<'de> {
    it: std::slice::Iter<'de, Field>,
    value: Option<&'de Sv>,
}

impl<'de> de::MapAccess<'de> for FieldsAcc<'de> {
    type Error = SpanError;
    fn next_key_seed<K: DeserializeSeed<'de>>(&mut self, seed: K) -> Result<Option<K::Value>, SpanError> {
        match self.it.next() {
            Some(f) => {
                self.value = Some(&f.value);
                let key = de::value::BorrowedStrDeserializer::<'de, SpanError>::new(f.name.as_str());
                with_span(seed.deserialize(key), f.name_span).map(Some)
            }
            None => Ok(None),
        }
    }
    fn next_value_seed<V: DeserializeSeed<'de>>(&mut self, seed: V) -> Result<V::Value, SpanError> {
        let v = self.value.take().expect("value after key");
        with_span(seed.deserialize(v), v.span)
    }
}

struct Enum<'de> {
    sv: &'de Sv,
}

impl<'de> de::EnumAccess<'de> for Enum<'de> {
    type Error = SpanError;
    type Variant = Self;
    fn variant_seed<V: DeserializeSeed<'de>>(self, seed: V) -> Result<(V::Value, Self), SpanError> {
        let (name, span) = match &self.sv.val {
            Val::Str(s) => (s.as_str(), self.sv.span),
            _ => self.sv.struct_name().expect("enum value has a name"),
        };
        let key = de::value::BorrowedStrDeserializer::<'de, SpanError>::new(name);
        let v = with_span(seed.deserialize(key), span)?;
        Ok((v, self))
    }
}

impl<'de> de::VariantAccess<'de> for Enum<'de> {
    type Error = SpanError;
    fn unit_variant(self) -> Result<(), SpanError> {
        match &self.sv.val {
            Val::Ident(_) | Val::Str(_) => Ok(()),
            Val::Tuple { items, .. } if items.is_empty() => Ok(()),
            _ => Err(SpanError::at("expected a unit variant without fields", self.sv.span)),
        }
    }
    fn newtype_variant_seed<T: DeserializeSeed<'de>>(self, seed: T) -> Result<T::Value, SpanError> {
        match &self.sv.val {
            Val::Tuple { items, .. } if items.len() == 1 => with_span(seed.deserialize(&items[0]), items[0].span),
            _ => Err(SpanError::at("expected one value in parentheses", self.sv.span)),
        }
    }
    fn tuple_variant<V: Visitor<'de>>(self, _len: usize, visitor: V) -> Result<V::Value, SpanError> {
        match &self.sv.val {
            Val::Tuple { items, .. } => visitor.visit_seq(Seq { it: items.iter() }),
            _ => Err(SpanError::at("expected a tuple variant", self.sv.span)),
        }
    }
    fn struct_variant<V: Visitor<'de>>(
        self,
        _fields: &'static [&'static str],
        visitor: V,
    ) -> Result<V::Value, SpanError> {
        match &self.sv.val {
            Val::Struct { fields, .. } => visitor.visit_map(FieldsAcc { it: fields.iter(), value: None }),
            Val::Tuple { items, .. } if items.is_empty() => visitor.visit_map(FieldsAcc { it: [].iter(), value: None }),
            Val::Ident(_) => visitor.visit_map(FieldsAcc { it: [].iter(), value: None }),
            _ => Err(SpanError::at("expected a struct variant `Name(field: ..)`", self.sv.span)),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Deserialize;

    #[derive(Deserialize, Debug, PartialEq)]
    #[serde(deny_unknown_fields)]
    enum Brdf {
        Ward { rho_d: f32, alpha: f32 },
        Lambert,
        Fixed(u8),
    }

    #[derive(Deserialize, Debug, PartialEq)]
    #[serde(deny_unknown_fields)]
    struct P {
        size: u32,
        brdf: Brdf,
        #[serde(default)]
        seed: Option<u64>,
        names: Vec<String>,
    }

    #[test]
    fn parameters_deserialize_and_a_type_error_points_at_its_value() {
        let src = "S(size: 64, brdf: Ward(rho_d: 0.5, alpha: 1), names: [\"a\", r\"b\"], seed: Some(3))";
        let sv = parse(src).unwrap();
        let p: P = from_sv(&sv).unwrap();
        assert_eq!(
            p,
            P {
                size: 64,
                brdf: Brdf::Ward { rho_d: 0.5, alpha: 1.0 },
                seed: Some(3),
                names: vec!["a".into(), "b".into()]
            }
        );
        let src = "S(\n  size: 64,\n  brdf: Lambert,\n  names: [1],\n)";
        let err = from_sv::<P>(&parse(src).unwrap()).unwrap_err();
        assert_eq!(line_col(src, err.span.unwrap().start), (4, 11), "{err:?}");
        let src = "S(size: -1, brdf: Fixed(2), names: [])";
        let err = from_sv::<P>(&parse(src).unwrap()).unwrap_err();
        assert_eq!(err.span.unwrap().start, src.find("-1").unwrap());
        let src = "S(size: 1, brdf: Lambert, names: [], colour: 2)";
        let err = from_sv::<P>(&parse(src).unwrap()).unwrap_err();
        assert_eq!(err.span.unwrap().start, src.find("colour").unwrap());
        assert!(err.message.contains("colour"));
    }

    #[test]
    fn syntax_errors_have_positions_and_comments_are_skipped() {
        let v = parse("// c\n[1, /* x */ 2.5, -inf, 'c', {\"k\": None}, ()]").unwrap();
        match v.val {
            Val::List(items) => {
                assert_eq!(items.len(), 6);
                assert_eq!(items[1].val, Val::Float(2.5));
                assert_eq!(items[2].val, Val::Float(f64::NEG_INFINITY));
                assert_eq!(items[5].val, Val::Unit);
            }
            other => panic!("{other:?}"),
        }
        let src = "A(\n x: 1\n y: 2)";
        let e = parse(src).unwrap_err();
        assert_eq!(line_col(src, e.span.unwrap().start), (3, 2));
        assert!(parse("\"abc").is_err());
        assert!(parse("A(x: 1, x: 2)").unwrap_err().message.contains("duplicate"));
    }

    #[test]
    fn the_parser_never_panics_on_truncated_or_garbled_text() {
        let src = "Recipe(version: 2, nodes: {\"a\": K(p: [1, 2.5e3, 'x', \"s\\u{41}\"], q: Some(r#\"t\"#))}, o: ())";
        parse(src).unwrap();
        for end in 0..src.len() {
            if src.is_char_boundary(end) {
                let _ = parse(&src[..end]);
            }
        }
        for (i, _) in src.char_indices() {
            let mut s = src.to_string();
            s.replace_range(i..i + 1, "\u{e9}");
            let _ = parse(&s);
        }
    }
}
