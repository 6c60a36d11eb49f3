//! `focus-dff offline RECORD… --out DIR`: the consumer's depth from focus on stack records
//! (from `focusctl dump` or `focus-sim render`), with the consumer's own checks and the same
//! `[dff]` → [`DffParams`] mapping, so an offline result is what the live consumer would
//! have published for that stack. Each result is the input record plus `depth.npy`,
//! `confidence.npy` (and previews, an error picture when the record has ground truth) under
//! `DIR/<record's name>`; `focusctl score` scores them.

use std::borrow::Cow;
use std::collections::HashSet;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, Context};
use focusd_core::config::Config;
use focusd_core::depthmap::score;
use focusd_dff::{DepthFromFocus, DffParams, FocalStack};
use focusd_node::process::{Exit, Failure, OrExit};
use focusd_record::{DepthMap, Record};

use crate::common;

/// What `offline` was asked for.
pub struct OfflineOptions {
    /// Record directories.
    pub records: Vec<PathBuf>,
    /// Where the results go.
    pub out: PathBuf,
    /// Method name written into each result.
    pub method: String,
}

/// Runs depth from focus on every record.
///
/// # Errors
/// [`Exit::Config`] for an unusable record (named, with the reason) or two records of one
/// name; [`Exit::Runtime`] when a result cannot be written.
pub fn offline(cfg: &Config, opts: &OfflineOptions) -> Result<(), Failure> {
    if opts.records.is_empty() {
        return Err(Failure::new(
            Exit::Config,
            anyhow!(
                "give at least one stack record directory (from focusctl dump or focus-sim render)"
            ),
        ));
    }
    let mut seen = HashSet::new();
    let mut names = Vec::with_capacity(opts.records.len());
    for r in &opts.records {
        let name = record_name(r).or_exit(Exit::Config)?;
        if !seen.insert(name.clone()) {
            return Err(Failure::new(
                Exit::Config,
                anyhow!(
                    "two records are named {name:?}: their results would land in the same \
                     directory under --out; rename one"
                ),
            ));
        }
        names.push(name);
    }
    let params = DffParams::from_config(&cfg.dff);
    let mut dff: Option<DepthFromFocus> = None;
    for (path, name) in opts.records.iter().zip(&names) {
        let rec = Record::read(path)
            .with_context(|| format!("cannot read the stack record {}", path.display()))
            .or_exit(Exit::Config)?;
        let result = run_one(&rec, &params, &mut dff)
            .with_context(|| format!("{}: no depth from focus", path.display()))
            .or_exit(Exit::Config)?;
        let (map, far_bound, line) = result;
        let mut out = rec;
        out.meta.source = format!("{} → focus-dff offline", out.meta.source);
        out.meta.depth_method = Some(opts.method.clone());
        out.meta.depth_far_bound_m = far_bound;
        out.depth = Some(map);
        let dest = opts.out.join(name);
        out.write(&dest)
            .with_context(|| format!("cannot write {}", dest.display()))
            .or_exit(Exit::Runtime)?;
        println!("{}: {line} → {}", path.display(), dest.display());
    }
    Ok(())
}

type OneResult = (DepthMap<'static>, Option<f32>, String);

/// Depth and confidence of one record, through the consumer's checks.
fn run_one(
    rec: &Record<'_>,
    params: &DffParams,
    slot: &mut Option<DepthFromFocus>,
) -> anyhow::Result<OneResult> {
    let m = &rec.meta;
    let rounded: Vec<i32> = m
        .slices
        .iter()
        .map(|s| {
            #[expect(
                clippy::cast_possible_truncation,
                reason = "controls are small integers"
            )]
            let c = s.focus_control.round() as i32;
            c
        })
        .collect();
    if let Some(s) = m
        .slices
        .iter()
        .find(|s| (s.focus_control - s.focus_control.round()).abs() > 1e-6)
    {
        anyhow::bail!(
            "slice {} was taken at the fractional focus control {}, which no stack can carry; \
             render it again with this focus-sim (it plans integer controls)",
            s.file,
            s.focus_control
        );
    }
    let controls = common::checked_controls(rounded)?;
    let lens_meta = m.lens.map(|l| (l.model(), l.breathing_per_control));
    let (lens, breathing) = common::checked_lens(lens_meta, &controls)?;
    let principal = m
        .intrinsics
        .map_or((f64::from(m.width) / 2.0, f64::from(m.height) / 2.0), |k| {
            (k.cx, k.cy)
        });
    let dff = match slot {
        Some(d) if (d.width(), d.height()) == (m.width, m.height) => d,
        slot => slot.insert(DepthFromFocus::new(m.width, m.height, params.clone())?),
    };
    dff.set_alignment(common::alignment_about(
        principal, &lens, breathing, &controls,
    ));
    let packed: Vec<u8> = rec.slices.iter().flat_map(|s| s.iter().copied()).collect();
    let stack = FocalStack::packed(&packed, m.width, m.height, &controls)?;
    let n = m.width as usize * m.height as usize;
    let (mut depth, mut conf) = (vec![0.0_f32; n], vec![0.0_f32; n]);
    let stats = dff.compute(&stack, &lens, &mut depth, &mut conf)?;
    let mut line = format!(
        "{} slices, coverage {:.1} %",
        controls.len(),
        100.0 * stats.coverage()
    );
    if let Some(s) = dff.noise_sigma() {
        let _ = write!(line, ", noise σ {s:.2} DN");
    }
    if let (Some(b), true) = (dff.far_bound_m(), stats.farther > 0) {
        #[expect(clippy::cast_precision_loss, reason = "pixel counts")]
        let share = 100.0 * stats.farther as f64 / stats.pixels.max(1) as f64;
        let _ = write!(line, ", {share:.1} % farther than {b:.2} m");
    }
    if let Some(t) = &rec.ground_truth_m {
        let s = score(&depth, None, 0.0, t);
        let _ = write!(line, ", AbsRel {:.4} against ground truth", s.abs_rel);
    }
    let far = dff.far_bound_m().filter(|_| stats.farther > 0);
    Ok((
        DepthMap {
            depth_m: Cow::Owned(depth),
            confidence: Cow::Owned(conf),
        },
        far,
        line,
    ))
}

/// The name a record's result gets under `--out`: its directory's name.
fn record_name(path: &Path) -> anyhow::Result<String> {
    let canonical = path
        .canonicalize()
        .with_context(|| format!("stack record {}", path.display()))?;
    canonical
        .file_name()
        .and_then(|n| n.to_str())
        .map(str::to_owned)
        .ok_or_else(|| {
            anyhow!(
                "{} has no directory name to name its result by",
                path.display()
            )
        })
}
