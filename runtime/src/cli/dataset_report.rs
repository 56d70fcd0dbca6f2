//! The `datagen` commands that read finished datasets: `eval` (Table I and errors against exact
//! geometry), `verify` (every file against the manifest) and `stats` (plots and a contact sheet).

use std::path::PathBuf;
use std::time::Instant;

use super::datagen::e;
use super::CliResult;
use crate::cli_err;
use matchgs_splat::dataset;
use matchgs_splat::image_io::write_atomic;

#[derive(clap::Args)]
pub struct EvalArgs {
    #[arg(long)]
    pub dataset: PathBuf,
    /// Exact geometry (default: the one recorded by `run --geometry`).
    #[arg(long)]
    pub geometry: Option<PathBuf>,
    /// Pairs evaluated at most.
    #[arg(long, default_value_t = 16)]
    pub pairs: usize,
    /// Pixel stride.
    #[arg(long, default_value_t = 2)]
    pub stride: usize,
    /// Pixels this many Gaussian σ (projected) from an exact silhouette or crease are left out of the
    /// comparison with exact geometry (the splats' soft edges extend past the analytic edges).
    #[arg(long, default_value_t = 2.5)]
    pub margin_sigma: f64,
}

/// Checks the numeric options of `eval`.
pub fn check_eval_args(a: &EvalArgs) -> CliResult {
    if a.pairs == 0 {
        return Err(cli_err!("--pairs 0: evaluate at least one pair"));
    }
    if a.stride == 0 || a.stride > 1 << 16 {
        return Err(cli_err!("--stride {}: must be in 1..=65536", a.stride));
    }
    if !(a.margin_sigma.is_finite() && (0.0..=1000.0).contains(&a.margin_sigma)) {
        return Err(cli_err!("--margin-sigma {}: must be a finite number in [0, 1000]", a.margin_sigma));
    }
    Ok(())
}

pub fn eval_cmd(a: EvalArgs) -> CliResult {
    check_eval_args(&a)?;
    let cfg_path = a.dataset.join("config.json");
    if !a.dataset.is_dir() {
        return Err(cli_err!("--dataset {}: no such folder", a.dataset.display()));
    }
    if !cfg_path.exists() {
        return Err(cli_err!(
            "{} not found: {} is not a dataset made by `matchgs datagen run`",
            cfg_path.display(),
            a.dataset.display()
        ));
    }
    // eval writes eval.json into the dataset: it is a writer.
    let _lock = dataset::DatasetLock::acquire(&a.dataset, dataset::LockMode::Exclusive, "evaluate").map_err(e)?;
    let geo_path = match &a.geometry {
        Some(p) => Some(p.clone()),
        None => {
            let cfg: serde_json::Value = serde_json::from_slice(
                &std::fs::read(&cfg_path).map_err(|er| cli_err!("cannot read {}: {er}", cfg_path.display()))?,
            )
            .map_err(|er| cli_err!("{}: {er}", cfg_path.display()))?;
            // Datasets written before paths were recorded absolute: relative to the working
            // directory, else to the dataset folder.
            cfg.get("geometry").and_then(|g| g.as_str()).map(PathBuf::from).map(|g| {
                if g.is_relative() && !g.exists() && a.dataset.join(&g).exists() {
                    a.dataset.join(g)
                } else {
                    g
                }
            })
        }
    };
    let geometry = geo_path.as_deref().map(dataset::read_geometry).transpose().map_err(e)?;
    let t0 = Instant::now();
    let rep = dataset::evaluate(&a.dataset, geometry.as_ref(), a.pairs, a.stride, a.margin_sigma).map_err(e)?;
    crate::outln!("Table I on {} pairs (both directions, stride {}):", rep.pairs, rep.stride);
    crate::outln!(
        "| depth | matches | Epi. exact f64 | Epi. LoFTR f32 warp (matches) | Rel. | depth err. median vs exact | match err. median / p99 (px) | within 0.1 px: all / planar / curved |"
    );
    crate::outln!("|---|---|---|---|---|---|---|---|");
    for r in &rep.rows {
        let (dm, pm, w) = match &r.analytic {
            Some(x) => (
                format!("{:.4} %", 100.0 * x.depth_rel_median),
                format!("{:.4} / {:.4}", x.match_px_median, x.match_px_p99),
                format!(
                    "{:.2} % / {:.2} % / {:.2} % (margin {} σ)",
                    100.0 * x.within_0_1px,
                    100.0 * x.planar_within_0_1px,
                    100.0 * x.curved_within_0_1px,
                    x.margin_sigma
                ),
            ),
            None => ("-".into(), "-".into(), "-".into()),
        };
        let t = &r.table_i;
        crate::outln!(
            "| {} | {} | {:.3e} | {:.3e} ({}) | {:.4} | {dm} | {pm} | {w} |",
            r.depth,
            t.matches,
            t.epipolar,
            t.loftr_epipolar,
            t.loftr_matches,
            t.relative
        );
    }
    let json = serde_json::to_string_pretty(&rep).map_err(|er| cli_err!("{er}"))?;
    write_atomic(&a.dataset.join("eval.json"), json.as_bytes()).map_err(e)?;
    dataset::add_to_manifest(&a.dataset, "eval.json").map_err(e)?;
    crate::outln!("wrote {} in {:.1} s", a.dataset.join("eval.json").display(), t0.elapsed().as_secs_f64());
    Ok(())
}

#[derive(clap::Args)]
pub struct VerifyArgs {
    #[arg(long)]
    pub dataset: PathBuf,
}

pub fn verify_cmd(a: VerifyArgs) -> CliResult {
    let rep = dataset::verify(&a.dataset).map_err(e)?;
    for p in &rep.problems {
        crate::outln!("damaged: {p}");
    }
    if !rep.finished {
        return Err(cli_err!(
            "{} is not finished: {} of {} views done and intact, no manifest.json (finish it with `matchgs datagen run`){}",
            a.dataset.display(),
            rep.views_done,
            rep.views,
            if rep.problems.is_empty() { String::new() } else { format!("; {} problems", rep.problems.len()) }
        ));
    }
    if !rep.problems.is_empty() {
        return Err(cli_err!(
            "{}: {} problems (first: {}); `matchgs datagen run` with the dataset's options repairs it",
            a.dataset.display(),
            rep.problems.len(),
            rep.problems[0]
        ));
    }
    crate::outln!(
        "{}: intact: {} views, {} files, {} checked (size and CRC-32)",
        a.dataset.display(),
        rep.views,
        rep.files,
        super::limits::human(rep.bytes)
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct StatsArgs {
    /// Output folder (created): the plots, contact_sheet.png and stats.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Dataset folders (made by `datagen run`), or folders searched for datasets below them.
    #[arg(required = true, value_name = "DATASET")]
    pub datasets: Vec<PathBuf>,
    /// Pairs on the contact sheet (spread over the datasets).
    #[arg(long, default_value_t = 8)]
    pub pairs: usize,
    /// Pixel stride of the scale-ratio estimate.
    #[arg(long, default_value_t = 8)]
    pub stride: usize,
    /// Seed of the contact sheet's choice of pairs.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
}

/// Checks the numeric options of `stats`.
pub fn check_stats_args(a: &StatsArgs) -> CliResult {
    if !(1..=64).contains(&a.pairs) {
        return Err(cli_err!("--pairs {}: must be in 1..=64", a.pairs));
    }
    if !(1..=256).contains(&a.stride) {
        return Err(cli_err!("--stride {}: must be in 1..=256", a.stride));
    }
    Ok(())
}

pub fn stats_cmd(a: StatsArgs) -> CliResult {
    check_stats_args(&a)?;
    let t0 = Instant::now();
    let sets = dataset::find_datasets(&a.datasets).map_err(e)?;
    let o = dataset::StatsOptions { sheet_pairs: a.pairs, stride: a.stride, seed: a.seed };
    let rep = dataset::write_stats(&sets, &a.out, &o).map_err(e)?;
    let med = |v: Vec<f64>| {
        let mut v = v;
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied().unwrap_or(f64::NAN)
    };
    for d in &rep.datasets {
        crate::outln!(
            "{}: {} views, {} pairs; median overlap {:.2}, rotation {:.1} deg, |log2 scale ratio| {:.2}, depth {:.3}; sources: {}",
            d.name,
            d.views,
            d.pairs,
            med(d.overlap.clone()),
            med(d.rotation_deg.clone()),
            med(d.scale_log2.iter().flatten().map(|x| x.abs()).collect()),
            d.depth_median,
            d.sources.by_kind.iter().map(|(k, v)| format!("{k} {v}")).collect::<Vec<_>>().join(", ")
        );
    }
    crate::outln!(
        "wrote {} files ({}, stats.json) for {} datasets to {} in {:.1} s",
        rep.plots.len() + 1,
        rep.plots.iter().filter(|p| !p.contains('/')).cloned().collect::<Vec<_>>().join(", "),
        rep.datasets.len(),
        a.out.display(),
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}
