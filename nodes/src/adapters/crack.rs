//! Nodes `Crack` (generate a procedural leather crack pattern),
//! `CrackMorph` (between two patterns) and `CrackFit` (to a height map).

use crate::crack::{fit, generate, morph, preview, sites_to_ron, CrackParams, CrackPattern, FitParams, MorphParams};
use crate::Image;
use meso_engine::{Ctx, FileOutput, Metrics, Node, NodeError, ParamError, Port};
use serde::{Deserialize, Serialize};
use std::path::PathBuf;

const PATTERN_OUTPUTS: &[Port] = &[
    Port::new("pattern", &["CrackPattern"], "sites and height field"),
    Port::new("height", &["Image"], "the height field (channel height)"),
    Port::new("preview", &["Image"], "a grey preview"),
];

fn output_pattern(ctx: &mut Ctx, pattern: CrackPattern) {
    ctx.output("height", pattern.height.clone());
    ctx.output("preview", preview(&pattern));
    ctx.output("pattern", pattern);
}

fn invalid(e: impl std::fmt::Display) -> ParamError {
    ParamError::whole(e.to_string())
}

pub struct Crack;

impl Node for Crack {
    const KIND: &'static str = "Crack";
    // 3: the tiled crack profile picks the deepest crack in the log domain
    // (heights equal to version 2 up to rounding).
    const VERSION: u32 = 3;
    const DOC: &'static str = "Generate a procedural leather crack pattern (generalized Voronoi of polyline sites)";
    const INPUTS: &'static [Port] =
        &[Port::new("density", &["Image"], "site density (any size); default Perlin turbulence").optional()];
    const OUTPUTS: &'static [Port] = PATTERN_OUTPUTS;
    type Params = CrackParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        p.validate().map_err(invalid)
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let pattern = generate(p, ctx.input_opt::<Image>("density")?)?;
        output_pattern(ctx, pattern);
        Ok(())
    }
}

pub struct CrackMorph;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CrackMorphParams {
    /// 0 gives `from`, 1 gives `to`.
    pub t: f64,
    #[serde(default)]
    pub morph: MorphParams,
}

impl Node for CrackMorph {
    const KIND: &'static str = "CrackMorph";
    // 3: unmatched sites split off or merge into their nearest matched
    // site instead of fading by a power weight.
    const VERSION: u32 = 3;
    const DOC: &'static str = "Morph between two crack patterns (Hungarian site correspondence) at t in [0, 1]";
    const INPUTS: &'static [Port] = &[
        Port::new("from", &["CrackPattern"], "pattern at t = 0"),
        Port::new("to", &["CrackPattern"], "pattern at t = 1"),
    ];
    const OUTPUTS: &'static [Port] = PATTERN_OUTPUTS;
    type Params = CrackMorphParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        if (0.0..=1.0).contains(&p.t) {
            Ok(())
        } else {
            Err(ParamError::field("t", format!("must be in [0, 1], got {}", p.t)))
        }
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let pattern = morph(ctx.input::<CrackPattern>("from")?, ctx.input::<CrackPattern>("to")?, p.t, &p.morph)?;
        output_pattern(ctx, pattern);
        Ok(())
    }
}

pub struct CrackFit;

impl Node for CrackFit {
    const KIND: &'static str = "CrackFit";
    // 3: the fitted field comes from the version 3 `Crack` render.
    // 4: markers from maxima of enough dynamics, cells merged and sites
    // refined by synthesis (params `dynamics`, `merge_rounds`,
    // `refine_passes` replace `marker_level`, `min_cell_area`).
    // 5: the opposite wedges around points where four cells meet are
    // joined before the pair merges.
    // 6: refinement bends vertices, halves its steps after two passes and
    // searches the crack width again between passes (`refine_passes` 4).
    const VERSION: u32 = 6;
    const DOC: &'static str = "Fit a crack pattern to a height map (watershed cells, medial-axis polyline sites)";
    const INPUTS: &'static [Port] = &[Port::new("heightmap", &["Image"], "a height map (first channel)")];
    const OUTPUTS: &'static [Port] = &[
        Port::new("pattern", &["CrackPattern"], "sites and height field"),
        Port::new("height", &["Image"], "the regenerated height field"),
        Port::new("preview", &["Image"], "a grey preview"),
        Port::new("metrics", &["Metrics"], "correlation with the input, cells, sites"),
    ];
    type Params = FitParams;

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let f = fit(ctx.input::<Image>("heightmap")?, p)?;
        let mut m = Metrics::new();
        m.set("correlation", f.correlation).set("cells", f.cells as f64).set("sites", f.pattern.sites.len() as f64);
        ctx.output("metrics", m);
        output_pattern(ctx, f.pattern);
        Ok(())
    }
}

pub struct SaveSites;

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SaveSitesParams {
    /// `.ron` or `.json`, under the output directory.
    pub path: PathBuf,
}

impl Node for SaveSites {
    const KIND: &'static str = "SaveSites";
    const VERSION: u32 = 1;
    const DOC: &'static str = "Write a crack pattern's polyline sites as RON or JSON";
    const INPUTS: &'static [Port] = &[Port::new("pattern", &["CrackPattern"], "the pattern")];
    const OUTPUTS: &'static [Port] = &[Port::new("metrics", &["Metrics"], "sites written")];
    type Params = SaveSitesParams;

    fn check(p: &Self::Params) -> Result<(), ParamError> {
        match p.path.extension().and_then(|e| e.to_str()) {
            Some("ron" | "json") => Ok(()),
            _ => Err(ParamError::field("path", "must end in .ron or .json")),
        }
    }

    fn output_files(p: &Self::Params) -> Vec<FileOutput> {
        vec![FileOutput::new("path", &p.path)]
    }

    fn run(p: &Self::Params, ctx: &mut Ctx) -> Result<(), NodeError> {
        let pattern = ctx.input::<CrackPattern>("pattern")?;
        let text = if p.path.extension().and_then(|e| e.to_str()) == Some("json") {
            crate::crack::sites_to_json(&pattern.sites)
        } else {
            sites_to_ron(&pattern.sites)
        };
        let n = pattern.sites.len();
        ctx.write_file(&p.path, text.as_bytes())?;
        let mut m = Metrics::new();
        m.set("sites", n as f64);
        ctx.output("metrics", m);
        Ok(())
    }
}
