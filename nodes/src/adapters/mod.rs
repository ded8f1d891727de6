//! Node adapters: the thin layer that declares each capability to the engine
//! (kind, version, ports, parameters) and calls the library function. The
//! list below is the whole set of node kinds and value decoders the `meso`
//! CLI knows; add a line per new adapter.

pub mod analogy;
pub mod budget;
pub mod common;
pub mod crack;
pub mod experiment;
pub mod factorize;
pub mod features;
pub mod image;
pub mod interpolate;
pub mod io;
pub mod render;
#[cfg(test)]
mod strategies;
pub mod synth;

pub use self::image::describe_file;

/// Registers every domain node kind and value decoder.
pub fn register(reg: &mut meso_engine::Registry) {
    reg.register_decoder("Image", crate::Image::decode_value);
    reg.register_decoder("Btf", crate::Btf::decode_value);
    reg.register_stream_decoder("Btf", crate::Btf::decode_file);
    reg.register_file_decoder("Btf", crate::btf::CachedBtf::open);
    reg.register_decoder("Metrics", meso_engine::Metrics::decode);
    reg.register_decoder("Factorized", crate::factorize::Factorized::decode_value);
    reg.register_decoder("Frames", crate::align::Frames::decode_value);
    reg.register_decoder("Dfmf", crate::formats::Dfmf::decode_value);
    reg.register_decoder("BdifFile", crate::formats::BdifFile::decode_value);
    reg.register_decoder("AnyBtf", common::AnyBtf::decode_value);
    reg.register_decoder("CrackPattern", crate::crack::CrackPattern::decode_value);
    reg.register_decoder("CoordMap", crate::analogy::CoordMap::decode_value);
    reg.register_decoder("AnalogySource", crate::analogy::SourceIndex::decode_value);
    reg.register_decoder("MaterialDb", crate::interpolate::MaterialDb::decode_value);
    reg.register::<image::LoadImage>();
    reg.register::<image::SaveImage>();
    reg.register::<synth::Synth>();
    reg.register::<render::Render>();
    reg.register::<render::Compare>();
    reg.register::<factorize::Decorrelate>();
    reg.register::<factorize::Factorize>();
    reg.register::<io::LoadBtf>();
    reg.register::<io::LoadDfmf>();
    reg.register::<io::SaveBtf>();
    reg.register::<features::Height>();
    reg.register::<features::Align>();
    reg.register::<features::Unalign>();
    reg.register::<features::FactorizeAligned>();
    reg.register::<experiment::Report>();
    reg.register::<experiment::Assert>();
    reg.register::<crack::Crack>();
    reg.register::<crack::CrackMorph>();
    reg.register::<crack::CrackFit>();
    reg.register::<crack::SaveSites>();
    reg.register::<analogy::BtfFeatures>();
    reg.register::<analogy::AnalogySource>();
    reg.register::<analogy::Analogy>();
    reg.register::<analogy::ApplyMap>();
    reg.register::<analogy::ApplyMapImage>();
    reg.register::<interpolate::Interpolate>();
    reg.register::<interpolate::MaterialDbNode>();
}
