//! `focusctl score RECORD… [--out DIR]`: scores the depth in stack records (from
//! `focus-dff offline`) against their ground truth — `AbsRel`, RMSE, MAE, MSE, δ < 1.25,
//! coverage, and the signed bias per true-depth bin — per record and pooled over all of
//! them; prints Markdown, and with `--out` writes `score.md`, `score.json` and each record's
//! signed error picture.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context, Result};
use focusd_core::depthmap::{score, score_by_depth, Score};
use focusd_node::process::{Exit, Failure, OrExit};
use focusd_record::{files, pictures, Record};
use serde_json::{json, Value};

/// What `score` was asked for.
#[derive(Debug, clap::Args)]
pub struct ScoreArgs {
    /// Stack records with a depth result (`focus-dff offline`) and ground truth.
    #[arg(required = true)]
    records: Vec<PathBuf>,
    /// Pixels below this confidence count as having no depth.
    #[arg(long, default_value_t = 0.0)]
    min_confidence: f32,
    /// True-depth bin edges for the bias table, metres, comma-separated.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "0.3,0.5,0.75,1,1.5,2,3,4,6"
    )]
    bins_m: Vec<f32>,
    /// Also write `score.md`, `score.json` and `RECORD_error.png` here.
    #[arg(long, short)]
    out: Option<PathBuf>,
}

struct Scored {
    name: String,
    method: String,
    overall: Score,
    bins: Vec<(f32, f32, Score)>,
}

/// Scores every record.
///
/// # Errors
/// [`Exit::Config`] for bad flags or a record without a depth result or ground truth (named);
/// [`Exit::Runtime`] when the output cannot be written.
pub fn run(args: &ScoreArgs) -> Result<(), Failure> {
    check_args(args).or_exit(Exit::Config)?;
    let mut scored = Vec::new();
    let mut pooled: (Vec<f32>, Vec<f32>, Vec<f32>) = (Vec::new(), Vec::new(), Vec::new());
    let mut pictures_out = Vec::new();
    for path in &args.records {
        let rec = Record::read(path)
            .with_context(|| format!("cannot read the stack record {}", path.display()))
            .or_exit(Exit::Config)?;
        let (Some(d), Some(t)) = (&rec.depth, &rec.ground_truth_m) else {
            return Err(Failure::new(
                Exit::Config,
                anyhow!(
                    "{} has {}: score records written by `focus-dff offline` from stacks with \
                     ground truth (focus-sim render, or a simulator dump)",
                    path.display(),
                    if rec.depth.is_none() {
                        "no depth result (depth.npy)"
                    } else {
                        "no ground truth (ground_truth.npy)"
                    }
                ),
            ));
        };
        let conf = Some(&d.confidence[..]);
        let name = path.file_name().map_or_else(
            || path.display().to_string(),
            |n| n.to_string_lossy().into_owned(),
        );
        scored.push(Scored {
            method: rec.meta.depth_method.clone().unwrap_or_default(),
            overall: score(&d.depth_m, conf, args.min_confidence, t),
            bins: score_by_depth(&d.depth_m, conf, args.min_confidence, t, &args.bins_m),
            name: name.clone(),
        });
        pooled.0.extend_from_slice(&d.depth_m);
        pooled.1.extend_from_slice(&d.confidence);
        pooled.2.extend_from_slice(t);
        let png = files::png_bytes(&pictures::error_picture(
            &d.depth_m,
            t,
            rec.meta.width,
            rec.meta.height,
        ))
        .context("cannot encode the error picture")
        .or_exit(Exit::Runtime)?;
        pictures_out.push((format!("{name}_error.png"), png));
    }
    let all = Scored {
        name: "all".to_owned(),
        method: String::new(),
        overall: score(&pooled.0, Some(&pooled.1), args.min_confidence, &pooled.2),
        bins: score_by_depth(
            &pooled.0,
            Some(&pooled.1),
            args.min_confidence,
            &pooled.2,
            &args.bins_m,
        ),
    };
    let md = markdown(&scored, &all, args.min_confidence);
    print!("{md}");
    if let Some(dir) = &args.out {
        write_out(dir, &md, &to_json(&scored, &all, args), &pictures_out)
            .with_context(|| format!("--out {}", dir.display()))
            .or_exit(Exit::Runtime)?;
        println!(
            "wrote {}/score.md, score.json and the error pictures",
            dir.display()
        );
    }
    Ok(())
}

fn check_args(args: &ScoreArgs) -> Result<()> {
    if !(0.0..=1.0).contains(&args.min_confidence) {
        bail!(
            "--min-confidence {} is not a confidence from 0 to 1",
            args.min_confidence
        );
    }
    if args.bins_m.len() < 2
        || args.bins_m.iter().any(|b| !(b.is_finite() && *b >= 0.0))
        || args.bins_m.windows(2).any(|w| w[1] <= w[0])
    {
        bail!(
            "--bins-m {:?} are not increasing distances in metres (at least two), e.g. 0.5,1,2,4",
            args.bins_m
        );
    }
    Ok(())
}

fn markdown(scored: &[Scored], all: &Scored, min_confidence: f32) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "| record | method | AbsRel | RMSE m | MAE m | MSE m² | δ<1.25 | coverage | scored px |"
    );
    let _ = writeln!(s, "|---|---|---:|---:|---:|---:|---:|---:|---:|");
    for r in scored.iter().chain(std::iter::once(all)) {
        let o = &r.overall;
        let _ = writeln!(
            s,
            "| {} | {} | {:.4} | {:.3} | {:.3} | {:.4} | {:.3} | {:.1} % | {} |",
            r.name,
            r.method,
            o.abs_rel,
            o.rmse_m,
            o.mae_m,
            o.mse_m2,
            o.delta_1_25,
            100.0 * o.coverage,
            o.scored
        );
    }
    let _ = writeln!(
        s,
        "\nSigned bias (d − t)/t by true depth, all records (negative: reads too near); \
         confidence ≥ {min_confidence}:\n"
    );
    let _ = writeln!(
        s,
        "| true depth m | pixels scored | bias | AbsRel | coverage |"
    );
    let _ = writeln!(s, "|---|---:|---:|---:|---:|");
    for (lo, hi, b) in &all.bins {
        let _ = writeln!(
            s,
            "| {lo}–{hi} | {} | {:+.3} | {:.4} | {:.1} % |",
            b.scored,
            b.signed_rel,
            b.abs_rel,
            100.0 * b.coverage
        );
    }
    s
}

fn score_json(s: &Score) -> Value {
    let num = |v: f64| if v.is_finite() { json!(v) } else { Value::Null };
    json!({
        "abs_rel": num(s.abs_rel),
        "rmse_m": num(s.rmse_m),
        "mae_m": num(s.mae_m),
        "mse_m2": num(s.mse_m2),
        "delta_1_25": num(s.delta_1_25),
        "signed_rel": num(s.signed_rel),
        "coverage": num(s.coverage),
        "scored": s.scored,
    })
}

fn scored_json(r: &Scored) -> Value {
    json!({
        "record": r.name,
        "method": r.method,
        "score": score_json(&r.overall),
        "by_true_depth": r.bins.iter().map(|(lo, hi, b)| json!({
            "from_m": lo, "to_m": hi, "score": score_json(b)
        })).collect::<Vec<_>>(),
    })
}

fn to_json(scored: &[Scored], all: &Scored, args: &ScoreArgs) -> Value {
    json!({
        "min_confidence": args.min_confidence,
        "records": scored.iter().map(scored_json).collect::<Vec<_>>(),
        "all": scored_json(all),
    })
}

fn write_out(dir: &Path, md: &str, json: &Value, pictures_out: &[(String, Vec<u8>)]) -> Result<()> {
    files::check_output_dir(dir).map_err(|e| anyhow!("{}", e.0))?;
    files::create_private_dir(dir).context("cannot create it")?;
    let put = |name: &str, bytes: &[u8]| -> Result<()> {
        let p = dir.join(name);
        files::write_private(&p, bytes).with_context(|| format!("cannot write {}", p.display()))
    };
    put("score.md", md.as_bytes())?;
    put("score.json", serde_json::to_string_pretty(json)?.as_bytes())?;
    for (name, png) in pictures_out {
        put(name, png)?;
    }
    Ok(())
}
