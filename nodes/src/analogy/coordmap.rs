//! `CoordMap`: the result of an analogy, per target texel the source texel
//! it copies. Applying it is a gather, so one map edits a dense BTF, the
//! per-texel coefficients of a factorized BTF and every other per-texel map
//! of the material identically.

use super::AnalogyError;
use crate::btf::{Btf, BtfSource};
use crate::factorize::{Block, ChannelBlocks, Factorized, Repr};
use crate::formats::{Dfmf, Factors};
use crate::image::Image;
use meso_engine::codec::{Reader, Writer};
use meso_engine::{CodecError, Data, Value};
use std::any::Any;
use std::sync::Arc;

/// Per target texel (row-major, `width x height`) the source texel `(x, y)`
/// in a source of `source_width x source_height`. Invariant: every
/// coordinate is inside the source.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct CoordMap {
    width: usize,
    height: usize,
    source_width: usize,
    source_height: usize,
    /// `[x0, y0, x1, y1, ...]`.
    coords: Vec<u32>,
}

impl CoordMap {
    /// Panics if a coordinate is outside the source or the length is wrong (caller bugs).
    pub fn new(width: usize, height: usize, source_width: usize, source_height: usize, coords: Vec<u32>) -> Self {
        assert_eq!(coords.len(), 2 * width * height, "coord map length");
        assert!(
            coords.chunks(2).all(|c| (c[0] as usize) < source_width && (c[1] as usize) < source_height),
            "coordinate outside the source"
        );
        Self { width, height, source_width, source_height, coords }
    }

    /// Each texel maps to itself.
    pub fn identity(width: usize, height: usize) -> Self {
        let coords = (0..width * height).flat_map(|j| [(j % width) as u32, (j / width) as u32]).collect();
        Self { width, height, source_width: width, source_height: height, coords }
    }

    pub fn width(&self) -> usize {
        self.width
    }
    pub fn height(&self) -> usize {
        self.height
    }
    pub fn source_width(&self) -> usize {
        self.source_width
    }
    pub fn source_height(&self) -> usize {
        self.source_height
    }
    pub fn coords(&self) -> &[u32] {
        &self.coords
    }
    /// Source texel of target texel (x, y).
    pub fn get(&self, x: usize, y: usize) -> (usize, usize) {
        let i = 2 * (y * self.width + x);
        (self.coords[i] as usize, self.coords[i + 1] as usize)
    }
    /// Source texel index (`y W_s + x`) of target texel index `j`.
    pub fn source_index(&self, j: usize) -> usize {
        self.coords[2 * j + 1] as usize * self.source_width + self.coords[2 * j] as usize
    }

    /// The map as a 2-channel image of normalised source coordinates
    /// `((x + 0.5) / W_s, (y + 0.5) / H_s)`, for previews.
    pub fn to_image(&self) -> Image {
        let data = self
            .coords
            .chunks(2)
            .flat_map(|c| {
                [(c[0] as f32 + 0.5) / self.source_width as f32, (c[1] as f32 + 0.5) / self.source_height as f32]
            })
            .collect();
        Image::from_data(self.width, self.height, 2, data).with_names(["u", "v"])
    }

    fn check_source(&self, w: usize, h: usize, what: &'static str) -> Result<(), AnalogyError> {
        if (w, h) != (self.source_width, self.source_height) {
            return Err(AnalogyError::Size {
                what,
                want_w: self.source_width,
                want_h: self.source_height,
                got_w: w,
                got_h: h,
            });
        }
        Ok(())
    }
}

/// Gathers rows of `row_len` values per source texel (texel-major,
/// `src_rows.len() == source texels * row_len`) into rows per target texel.
/// This is what a factorized BTF calls with its per-texel coefficients.
pub fn apply_to_rows(map: &CoordMap, src_rows: &[f32], row_len: usize) -> Result<Vec<f32>, AnalogyError> {
    let want = map.source_width * map.source_height * row_len;
    if src_rows.len() != want {
        return Err(AnalogyError::Length { what: "source rows", want, got: src_rows.len() });
    }
    let mut out = Vec::with_capacity(map.width * map.height * row_len);
    for j in 0..map.width * map.height {
        let s = map.source_index(j);
        out.extend_from_slice(&src_rows[s * row_len..(s + 1) * row_len]);
    }
    Ok(out)
}

/// The image every target texel of which is the mapped source texel (all channels).
pub fn apply_to_image(map: &CoordMap, src: &Image) -> Result<Image, AnalogyError> {
    map.check_source(src.width(), src.height(), "image to gather")?;
    let data = apply_to_rows(map, src.data(), src.channels())?;
    Ok(Image::from_data(map.width, map.height, src.channels(), data).with_names(src.names().to_vec()))
}

/// The edited BTF: each target texel gets the mapped source texel's
/// reflectance functions in every channel (no refit, no resampling).
pub fn apply_to_btf(map: &CoordMap, src: &Btf) -> Result<Btf, AnalogyError> {
    map.check_source(src.width(), src.height(), "BTF to gather")?;
    let mut data = Vec::with_capacity(map.width * map.height * src.channels() * src.angular());
    for c in 0..src.channels() {
        data.extend(apply_to_rows(map, src.channel(c), src.angular())?);
    }
    Ok(Btf::from_data(map.width, map.height, src.channels(), src.views().clone(), src.lights().clone(), data)?)
}

/// The texels of any source gathered through `map` into a dense BTF
/// (refused before allocating over `budget` bytes): one texel-chunk read
/// per output texel, so a file-backed source is read once, texel by texel.
pub fn apply_to_source(map: &CoordMap, src: &dyn BtfSource, budget: u64) -> Result<Btf, AnalogyError> {
    map.check_source(src.width(), src.height(), "BTF to gather")?;
    let (c, m) = (src.channels(), src.angular_count());
    let mut out = Btf::zeros(map.width, map.height, c, src.views().clone(), src.lights().clone(), budget)?;
    let mut row = vec![0f32; c * m];
    for j in 0..map.width * map.height {
        src.read_texels(map.source_index(j), 1, &mut row)?;
        for ch in 0..c {
            out.reflectance_mut(ch, j).copy_from_slice(&row[ch * m..(ch + 1) * m]);
        }
    }
    Ok(out)
}

/// A global factorization gathered through `map`: each output texel takes
/// its source texel's spatial coefficient rows; the angular factors, the
/// colour transform and so every decoded value are unchanged (an edit of
/// the compressed BTF without refitting, dissertation ch. 8). `None` for
/// block-wise and Tucker factorizations, whose spatial structure a gather
/// does not preserve.
pub fn apply_to_factorized(map: &CoordMap, f: &Factorized) -> Result<Option<Factorized>, AnalogyError> {
    map.check_source(f.width, f.height, "BTF to gather")?;
    let Repr::Blocks(chans) = &f.repr else { return Ok(None) };
    if !chans.iter().all(|c| c.row_clusters == 1 && c.col_clusters == 1) {
        return Ok(None);
    }
    let n = map.width * map.height;
    let chans = chans
        .iter()
        .map(|cb| {
            let b = &cb.blocks[0];
            let k = b.rank;
            let mut spatial = Vec::with_capacity(n * k);
            for j in 0..n {
                let s = cb.row_local[map.source_index(j)] as usize;
                spatial.extend_from_slice(&b.spatial[s * k..(s + 1) * k]);
            }
            ChannelBlocks::whole(Block { rows: n, spatial, ..b.clone() })
        })
        .collect();
    Ok(Some(Factorized {
        width: map.width,
        height: map.height,
        repr: Repr::Blocks(chans),
        method: format!("{} gathered", f.method),
        ..f.clone()
    }))
}

/// A DFMF gathered through `map`: its `SV` rows (and per-texel rotations,
/// if it has them) are gathered, `U` and the colour model are kept.
pub fn apply_to_dfmf(map: &CoordMap, d: &Dfmf) -> Result<Dfmf, AnalogyError> {
    map.check_source(d.width(), d.height(), "BTF to gather")?;
    let mut parts = d.parts().clone();
    let (n, texels) = (map.width * map.height, d.width() * d.height());
    for ch in &mut parts.channels {
        let k = ch.k;
        ch.sv = match &ch.sv {
            Factors::F32(v) => Factors::F32((0..n).flat_map(|j| v[map.source_index(j) * k..][..k].to_vec()).collect()),
            Factors::F64(v) => Factors::F64((0..n).flat_map(|j| v[map.source_index(j) * k..][..k].to_vec()).collect()),
        };
    }
    if parts.rotations.len() == texels && texels > 1 {
        parts.rotations = (0..n).map(|j| parts.rotations[map.source_index(j)]).collect();
    }
    parts.width = map.width;
    parts.height = map.height;
    Dfmf::from_parts(parts).map_err(|e| AnalogyError::Format(format!("gathered DFMF: {e}")))
}

impl Data for CoordMap {
    fn type_name(&self) -> &'static str {
        "CoordMap"
    }
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out);
        w.u64(self.width as u64);
        w.u64(self.height as u64);
        w.u64(self.source_width as u64);
        w.u64(self.source_height as u64);
        w.u32s(&self.coords);
    }
    fn as_any(&self) -> &dyn Any {
        self
    }
}

impl CoordMap {
    /// Decoder registered with the engine for the disk cache; checks every coordinate.
    pub fn decode_value(bytes: &[u8]) -> Result<Value, CodecError> {
        let mut r = Reader::new(bytes, "CoordMap");
        let w = r.u64()? as usize;
        let h = r.u64()? as usize;
        let sw = r.u64()? as usize;
        let sh = r.u64()? as usize;
        let coords = r.u32s()?;
        r.finish()?;
        if w.checked_mul(h).and_then(|n| n.checked_mul(2)) != Some(coords.len()) {
            return Err(CodecError::new("CoordMap", "size does not match the data"));
        }
        if !coords.chunks(2).all(|c| (c[0] as usize) < sw && (c[1] as usize) < sh) {
            return Err(CodecError::new("CoordMap", "coordinate outside the source"));
        }
        Ok(Arc::new(CoordMap { width: w, height: h, source_width: sw, source_height: sh, coords }))
    }
}
