//! The node kinds and value decoders a domain crate registers. The typed
//! [`Node`] trait is erased here into objects the engine can hold in one
//! table: a kind parses its parameters from the spanned recipe tree, and a
//! parsed parameter set can be hashed, checked, asked for its files and run.

use crate::canon::{self, CanonError};
use crate::data::{Decoder, FileDecoder, Metrics};
use crate::node::{Ctx, FileInput, FileOutput, InputSizes, Node, NodeError, ParamError, Port};
use crate::spanned::{self, SpanError, Sv};
use serde::de::{self, Visitor};
use std::collections::BTreeMap;
use std::fmt::Debug;
use std::marker::PhantomData;
use std::sync::Arc;

/// What `meso nodes` shows about a kind.
#[derive(Clone, Debug)]
pub struct KindInfo {
    pub kind: &'static str,
    pub version: u32,
    pub doc: &'static str,
    pub inputs: &'static [Port],
    pub outputs: &'static [Port],
    /// Parameter field names, in declaration order (empty if the parameter
    /// type is not a plain struct).
    pub params: Vec<&'static str>,
}

/// Node kinds by name and value decoders by type name.
#[derive(Clone, Default)]
pub struct Registry {
    kinds: BTreeMap<&'static str, Arc<dyn ErasedKind>>,
    decoders: BTreeMap<String, Decoder>,
    file_decoders: BTreeMap<String, FileDecoder>,
    stream_decoders: BTreeMap<String, FileDecoder>,
}

impl std::fmt::Debug for Registry {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Registry")
            .field("kinds", &self.kinds.keys().collect::<Vec<_>>())
            .field("decoders", &self.decoders.keys().collect::<Vec<_>>())
            .finish()
    }
}

impl Registry {
    /// An empty registry that already decodes [`Metrics`].
    pub fn new() -> Self {
        let mut r = Self::default();
        r.register_decoder("Metrics", Metrics::decode);
        r
    }

    /// Registers node kind `N` under `N::KIND`. Registering the same kind
    /// twice replaces the first (a caller bug in a domain crate's list,
    /// caught by `debug_assert!`).
    pub fn register<N: Node>(&mut self) -> &mut Self {
        debug_assert!(!self.kinds.contains_key(N::KIND), "node kind {} registered twice", N::KIND);
        let info = KindInfo {
            kind: N::KIND,
            version: N::VERSION,
            doc: N::DOC,
            inputs: N::INPUTS,
            outputs: N::OUTPUTS,
            params: field_names::<N::Params>(),
        };
        self.kinds.insert(N::KIND, Arc::new(Kind::<N> { info, _n: PhantomData }));
        self
    }

    /// Registers the disk-cache decoder of values whose
    /// [`crate::Data::type_name`] is `type_name`. Outputs of a type without a
    /// decoder are kept in memory only.
    pub fn register_decoder(&mut self, type_name: &str, decoder: Decoder) -> &mut Self {
        self.decoders.insert(type_name.to_string(), decoder);
        self
    }

    pub fn decoder(&self, type_name: &str) -> Option<Decoder> {
        self.decoders.get(type_name).copied()
    }

    /// Registers a decoder that opens a cached value of `type_name`
    /// file-backed (positioned reads from its cache object) instead of
    /// decoding it into memory. The engine uses it for inputs a running
    /// node declares in [`Node::FILE_BACKED_INPUTS`]; other readers get the
    /// in-memory decoder, which must be registered too.
    pub fn register_file_decoder(&mut self, type_name: &str, decoder: FileDecoder) -> &mut Self {
        self.file_decoders.insert(type_name.to_string(), decoder);
        self
    }

    pub fn file_decoder(&self, type_name: &str) -> Option<FileDecoder> {
        self.file_decoders.get(type_name).copied()
    }

    /// Registers a decoder that reads a cached value of `type_name` into
    /// memory straight from its object file (positioned reads), so a large
    /// value is not held twice (payload bytes and decoded value) while it
    /// loads. Used instead of the byte decoder when registered.
    pub fn register_stream_decoder(&mut self, type_name: &str, decoder: FileDecoder) -> &mut Self {
        self.stream_decoders.insert(type_name.to_string(), decoder);
        self
    }

    pub fn stream_decoder(&self, type_name: &str) -> Option<FileDecoder> {
        self.stream_decoders.get(type_name).copied()
    }

    /// Every registered kind, sorted by name.
    pub fn kinds(&self) -> impl Iterator<Item = &KindInfo> {
        self.kinds.values().map(|k| k.info())
    }

    pub fn kind(&self, name: &str) -> Option<&KindInfo> {
        self.kinds.get(name).map(|k| k.info())
    }

    pub(crate) fn erased(&self, name: &str) -> Option<&Arc<dyn ErasedKind>> {
        self.kinds.get(name)
    }

    /// Type names with a decoder, sorted.
    pub fn decoder_types(&self) -> impl Iterator<Item = &str> {
        self.decoders.keys().map(String::as_str)
    }
}

pub(crate) trait ErasedKind: Send + Sync {
    fn info(&self) -> &KindInfo;
    /// Parses the parameter fields (a struct value holding only them).
    fn parse(&self, sv: &Sv) -> Result<Box<dyn ErasedParams>, SpanError>;
}

pub(crate) trait ErasedParams: Send + Sync + Debug {
    fn canonical(&self) -> Result<Vec<u8>, CanonError>;
    fn check(&self) -> Result<(), ParamError>;
    fn files(&self) -> Vec<FileInput>;
    fn output_files(&self) -> Vec<FileOutput>;
    fn file_members(&self, file: &FileInput, resolved: &std::path::Path) -> Result<Vec<std::path::PathBuf>, String>;
    fn unused_inputs(&self, port: &str, bound: usize) -> Result<Vec<usize>, String>;
    fn run(&self, ctx: &mut Ctx) -> Result<(), NodeError>;
    fn memory_estimate(&self, inputs: &InputSizes) -> u64;
    fn file_backed(&self, port: &str) -> bool;
}

struct Kind<N> {
    info: KindInfo,
    _n: PhantomData<fn() -> N>,
}

impl<N: Node> ErasedKind for Kind<N> {
    fn info(&self) -> &KindInfo {
        &self.info
    }
    fn parse(&self, sv: &Sv) -> Result<Box<dyn ErasedParams>, SpanError> {
        let p: N::Params = spanned::from_sv(sv)?;
        Ok(Box::new(Params::<N>(p)))
    }
}

struct Params<N: Node>(N::Params);

impl<N: Node> Debug for Params<N> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        self.0.fmt(f)
    }
}

impl<N: Node> ErasedParams for Params<N> {
    fn canonical(&self) -> Result<Vec<u8>, CanonError> {
        canon::to_bytes(&self.0)
    }
    fn check(&self) -> Result<(), ParamError> {
        N::check(&self.0)
    }
    fn files(&self) -> Vec<FileInput> {
        N::files(&self.0)
    }
    fn output_files(&self) -> Vec<FileOutput> {
        N::output_files(&self.0)
    }
    fn file_members(&self, file: &FileInput, resolved: &std::path::Path) -> Result<Vec<std::path::PathBuf>, String> {
        N::file_members(&self.0, file, resolved)
    }
    fn unused_inputs(&self, port: &str, bound: usize) -> Result<Vec<usize>, String> {
        N::unused_inputs(&self.0, port, bound)
    }
    fn run(&self, ctx: &mut Ctx) -> Result<(), NodeError> {
        N::run(&self.0, ctx)
    }
    fn memory_estimate(&self, inputs: &InputSizes) -> u64 {
        N::memory_estimate(&self.0, inputs)
    }
    fn file_backed(&self, port: &str) -> bool {
        N::FILE_BACKED_INPUTS.contains(&port)
    }
}

/// The field names of a parameter struct, read from what its derived
/// `Deserialize` passes to `deserialize_struct`.
fn field_names<T: de::DeserializeOwned>() -> Vec<&'static str> {
    let mut names = Vec::new();
    let _ = T::deserialize(FieldNames(&mut names));
    names
}

struct FieldNames<'a>(&'a mut Vec<&'static str>);

impl<'de> de::Deserializer<'de> for FieldNames<'_> {
    type Error = SpanError;
    fn deserialize_any<V: Visitor<'de>>(self, _: V) -> Result<V::Value, SpanError> {
        Err(de::Error::custom("not a struct"))
    }
    fn deserialize_struct<V: Visitor<'de>>(
        self,
        _: &'static str,
        fields: &'static [&'static str],
        _: V,
    ) -> Result<V::Value, SpanError> {
        self.0.extend_from_slice(fields);
        Err(de::Error::custom("field names read"))
    }
    serde::forward_to_deserialize_any! {
        bool i8 i16 i32 i64 i128 u8 u16 u32 u64 u128 f32 f64 char str string bytes byte_buf option unit
        unit_struct newtype_struct seq tuple tuple_struct map enum identifier ignored_any
    }
}
