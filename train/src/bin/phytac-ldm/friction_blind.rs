//! `phytac-ldm friction-blind`: what a predictor blind only to μ would score.

use std::path::PathBuf;

use anyhow::{Context, Result};
use phytac_dataset::Dataset;
use std::fmt::Write as _;

use phytac_train::eval::FrictionBlind;

use crate::common::*;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[arg(long)]
    data: PathBuf,
    #[command(flatten)]
    split: SplitArgs,
    /// Model resolution, WxH (the shipped weights' 32x56).
    #[arg(long, default_value_t = 32)]
    width: usize,
    #[arg(long, default_value_t = 56)]
    height: usize,
    /// Output folder (friction_blind.json, friction_blind.md).
    #[arg(long, default_value = "out/friction_blind")]
    out: PathBuf,
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
            data,
            split: split_args,
            width,
            height,
            out,
        } = self;
        let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
        let sp = split(&ds, &split_args)?;
        println!("{}", sp.description);
        let mut md = format!(
        "# The friction-blind bound\n\nThe trajectory's own frame, in the goal frame's phase, nearest in force to 1.1·F_slip for the object's nominal μ (the geometric mean of its trials' μ), against the true goal at 1.1·F_slip for the trial's μ; {width} × {height}, one value per finger trajectory. `phytac-ldm friction-blind --data {}`.\n\nThe goal force's share in [1.0, 1.3]·F_slip, for three goals: 1.1·F_slip at the nominal μ (blind to μ); the same at the data set's mean lift acceleration too (blind to μ and the lift, as the goal model is); 1.1 times the object's typical F_slip (the geometric mean over its trials: blind to μ, the lift and the pose).\n\n| test set | trajectories | MAE | RMSE | PSNR dB | SSIM | picked the goal itself | force / goal force, quartiles | in band: μ-blind | μ- and lift-blind | object only | neighbour frame: RMSE, PSNR |\n|---|---|---|---|---|---|---|---|---|---|---|---|\n",
        data.display()
    );
        let mut json = serde_json::Map::new();
        let bound = FrictionBlind::load(&ds)?;
        for (name, test) in sp.tests.iter().filter(|(_, t)| !t.is_empty()) {
            let r = bound.bound(&ds, test, width, height)?;
            let _ = writeln!(
            md,
            "| {name} | {} | {:.4} | {:.4} | {:.2} | {:.4} | {:.0} % | {:.2} / {:.2} / {:.2} | {:.0} % | {:.0} % | {:.0} % | {:.4}, {:.2} |",
            r.tracks,
            r.oracle.mae,
            r.oracle.rmse,
            r.oracle.psnr,
            r.oracle.ssim,
            100.0 * r.exact_share,
            r.force_ratio_quartiles[0],
            r.force_ratio_quartiles[1],
            r.force_ratio_quartiles[2],
            100.0 * r.force_band_share,
            100.0 * r.lift_blind_band_share,
            100.0 * r.object_only_band_share,
            r.neighbour.rmse,
            r.neighbour.psnr
        );
            json.insert(name.clone(), serde_json::to_value(&r)?);
        }
        print!("{md}");
        std::fs::create_dir_all(&out)?;
        std::fs::write(out.join("friction_blind.md"), &md)?;
        std::fs::write(
            out.join("friction_blind.json"),
            serde_json::to_vec_pretty(&json)?,
        )?;
        println!("wrote {}", out.display());
        Ok(())
    }
}
