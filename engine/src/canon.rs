//! Canonical bytes of node parameters, hashed into cache keys. Every value
//! is written with a type tag; struct fields in declaration order with their
//! names; floats by bit pattern after folding `-0.0` into `0.0` and every NaN
//! into one NaN, so that equal parameters give equal keys and nothing about
//! how the recipe spelled them (`1` vs `1.0`, a default left out) leaks in.

use serde::ser::{self, Serialize};
use std::fmt;

/// Canonical bytes of `value`.
pub fn to_bytes<T: Serialize + ?Sized>(value: &T) -> Result<Vec<u8>, CanonError> {
    let mut s = Canon { out: Vec::new() };
    value.serialize(&mut s)?;
    Ok(s.out)
}

/// A parameter type that cannot be serialized (a custom `Serialize` failed).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("parameters cannot be serialized canonically: {0}")]
pub struct CanonError(pub String);

impl ser::Error for CanonError {
    fn custom<T: fmt::Display>(msg: T) -> Self {
        CanonError(msg.to_string())
    }
}

/// Folds -0.0 to 0.0 and any NaN to one canonical NaN.
pub fn canonical_f64(v: f64) -> u64 {
    if v.is_nan() {
        0x7ff8_0000_0000_0000
    } else if v == 0.0 {
        0
    } else {
        v.to_bits()
    }
}

struct Canon {
    out: Vec<u8>,
}

impl Canon {
    fn tag(&mut self, t: u8) {
        self.out.push(t);
    }
    fn str(&mut self, s: &str) {
        self.out.extend_from_slice(&(s.len() as u64).to_le_bytes());
        self.out.extend_from_slice(s.as_bytes());
    }
    fn int(&mut self, v: i128) {
        self.tag(b'i');
        self.out.extend_from_slice(&v.to_le_bytes());
    }
}

macro_rules! ints {
    ($($f:ident: $t:ty),*) => {$(
        fn $f(self, v: $t) -> Result<(), CanonError> {
            self.int(v as i128);
            Ok(())
        }
    )*};
}

impl ser::Serializer for &mut Canon {
    type Ok = ();
    type Error = CanonError;
    type SerializeSeq = Self;
    type SerializeTuple = Self;
    type SerializeTupleStruct = Self;
    type SerializeTupleVariant = Self;
    type SerializeMap = Self;
    type SerializeStruct = Self;
    type SerializeStructVariant = Self;

    ints!(serialize_i8: i8, serialize_i16: i16, serialize_i32: i32, serialize_i64: i64, serialize_i128: i128,
          serialize_u8: u8, serialize_u16: u16, serialize_u32: u32, serialize_u64: u64);

    fn serialize_u128(self, v: u128) -> Result<(), CanonError> {
        self.tag(b'U');
        self.out.extend_from_slice(&v.to_le_bytes());
        Ok(())
    }
    fn serialize_bool(self, v: bool) -> Result<(), CanonError> {
        self.tag(b'b');
        self.out.push(v as u8);
        Ok(())
    }
    fn serialize_f32(self, v: f32) -> Result<(), CanonError> {
        self.serialize_f64(v as f64)
    }
    fn serialize_f64(self, v: f64) -> Result<(), CanonError> {
        self.tag(b'f');
        self.out.extend_from_slice(&canonical_f64(v).to_le_bytes());
        Ok(())
    }
    fn serialize_char(self, v: char) -> Result<(), CanonError> {
        self.tag(b'c');
        self.out.extend_from_slice(&(v as u32).to_le_bytes());
        Ok(())
    }
    fn serialize_str(self, v: &str) -> Result<(), CanonError> {
        self.tag(b's');
        self.str(v);
        Ok(())
    }
    fn serialize_bytes(self, v: &[u8]) -> Result<(), CanonError> {
        self.tag(b'B');
        self.out.extend_from_slice(&(v.len() as u64).to_le_bytes());
        self.out.extend_from_slice(v);
        Ok(())
    }
    fn serialize_none(self) -> Result<(), CanonError> {
        self.tag(b'N');
        Ok(())
    }
    fn serialize_some<T: Serialize + ?Sized>(self, v: &T) -> Result<(), CanonError> {
        self.tag(b'S');
        v.serialize(self)
    }
    fn serialize_unit(self) -> Result<(), CanonError> {
        self.tag(b'u');
        Ok(())
    }
    fn serialize_unit_struct(self, name: &'static str) -> Result<(), CanonError> {
        self.tag(b'n');
        self.str(name);
        Ok(())
    }
    fn serialize_unit_variant(self, _: &'static str, _: u32, variant: &'static str) -> Result<(), CanonError> {
        self.tag(b'v');
        self.str(variant);
        Ok(())
    }
    fn serialize_newtype_struct<T: Serialize + ?Sized>(self, name: &'static str, v: &T) -> Result<(), CanonError> {
        self.tag(b'w');
        self.str(name);
        v.serialize(self)
    }
    fn serialize_newtype_variant<T: Serialize + ?Sized>(
        self,
        _: &'static str,
        _: u32,
        variant: &'static str,
        v: &T,
    ) -> Result<(), CanonError> {
        self.tag(b'V');
        self.str(variant);
        v.serialize(self)
    }
    fn serialize_seq(self, _: Option<usize>) -> Result<Self, CanonError> {
        self.tag(b'[');
        Ok(self)
    }
    fn serialize_tuple(self, _: usize) -> Result<Self, CanonError> {
        self.tag(b'(');
        Ok(self)
    }
    fn serialize_tuple_struct(self, name: &'static str, _: usize) -> Result<Self, CanonError> {
        self.tag(b'T');
        self.str(name);
        Ok(self)
    }
    fn serialize_tuple_variant(
        self,
        _: &'static str,
        _: u32,
        variant: &'static str,
        _: usize,
    ) -> Result<Self, CanonError> {
        self.tag(b'W');
        self.str(variant);
        Ok(self)
    }
    fn serialize_map(self, _: Option<usize>) -> Result<Self, CanonError> {
        self.tag(b'{');
        Ok(self)
    }
    fn serialize_struct(self, name: &'static str, _: usize) -> Result<Self, CanonError> {
        self.tag(b'<');
        self.str(name);
        Ok(self)
    }
    fn serialize_struct_variant(
        self,
        _: &'static str,
        _: u32,
        variant: &'static str,
        _: usize,
    ) -> Result<Self, CanonError> {
        self.tag(b'X');
        self.str(variant);
        Ok(self)
    }
}

macro_rules! compound {
    ($tr:ident, $method:ident) => {
        impl ser::$tr for &mut Canon {
            type Ok = ();
            type Error = CanonError;
            fn $method<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), CanonError> {
                self.tag(b',');
                v.serialize(&mut **self)
            }
            fn end(self) -> Result<(), CanonError> {
                self.tag(b'.');
                Ok(())
            }
        }
    };
}
compound!(SerializeSeq, serialize_element);
compound!(SerializeTuple, serialize_element);
compound!(SerializeTupleStruct, serialize_field);
compound!(SerializeTupleVariant, serialize_field);

impl ser::SerializeMap for &mut Canon {
    type Ok = ();
    type Error = CanonError;
    fn serialize_key<T: Serialize + ?Sized>(&mut self, k: &T) -> Result<(), CanonError> {
        self.tag(b',');
        k.serialize(&mut **self)
    }
    fn serialize_value<T: Serialize + ?Sized>(&mut self, v: &T) -> Result<(), CanonError> {
        self.tag(b':');
        v.serialize(&mut **self)
    }
    fn end(self) -> Result<(), CanonError> {
        self.tag(b'.');
        Ok(())
    }
}

macro_rules! fields {
    ($tr:ident) => {
        impl ser::$tr for &mut Canon {
            type Ok = ();
            type Error = CanonError;
            fn serialize_field<T: Serialize + ?Sized>(&mut self, name: &'static str, v: &T) -> Result<(), CanonError> {
                self.tag(b',');
                self.str(name);
                v.serialize(&mut **self)
            }
            fn end(self) -> Result<(), CanonError> {
                self.tag(b'.');
                Ok(())
            }
        }
    };
}
fields!(SerializeStruct);
fields!(SerializeStructVariant);

#[cfg(test)]
mod tests {
    use super::*;
    use serde::Serialize;

    #[derive(Serialize)]
    struct P {
        a: f32,
        b: Vec<u32>,
        c: Option<String>,
    }

    #[test]
    fn negative_zero_and_nans_fold_while_other_values_stay_distinct() {
        let k = |a: f32, b: Vec<u32>| to_bytes(&P { a, b, c: None }).unwrap();
        assert_eq!(k(0.0, vec![1]), k(-0.0, vec![1]));
        assert_eq!(k(f32::NAN, vec![1]), k(-f32::NAN, vec![1]));
        assert_ne!(k(1.0, vec![1]), k(1.0000001, vec![1]));
        assert_ne!(k(1.0, vec![1, 2]), k(1.0, vec![12]));
        assert_ne!(k(1.0, vec![]), to_bytes(&P { a: 1.0, b: vec![], c: Some(String::new()) }).unwrap());
    }
}
