//! `phytac-ldm predict`: one goal from files.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;

use phytac_models::phy_ldm::{GoalInput, PhyLdm, DEFAULT_DDIM_STEPS, DEFAULT_GOAL_SAMPLES};
use phytac_train::tensors::load_resized;

#[derive(clap::Args)]
pub(crate) struct Args {
    #[arg(long, default_value = "models/weights")]
    weights: PathBuf,
    /// First-contact frame (PNG, any size).
    #[arg(long)]
    first_contact: PathBuf,
    /// Contact-depth image (PNG, any size).
    #[arg(long)]
    depth: PathBuf,
    #[arg(long)]
    mass_g: f32,
    #[arg(long, default_value = "<unk>")]
    texture: String,
    #[arg(long)]
    command_mm: Option<f32>,
    /// Lever arm of the centre of mass about the closing axis, mm
    /// (RankGrasps' `lever_arm_mm`); unset means unknown.
    #[arg(long)]
    lever_arm_mm: Option<f32>,
    #[arg(long, default_value_t = DEFAULT_DDIM_STEPS as usize)]
    steps: usize,
    /// Draws averaged into the goal.
    #[arg(long, default_value_t = DEFAULT_GOAL_SAMPLES, value_parser = clap::value_parser!(u32).range(1..=64))]
    samples: u32,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output PNG.
    #[arg(long, default_value = "goal.png")]
    out: PathBuf,
}

impl Args {
    pub(crate) fn run(self) -> Result<()> {
        let Args {
            weights,
            first_contact,
            depth,
            mass_g,
            texture,
            command_mm,
            lever_arm_mm,
            steps,
            samples,
            seed,
            out,
        } = self;
        let model = PhyLdm::load(&weights, &Device::Cpu)?;
        let (w, h) = (
            model.config.image_width as u32,
            model.config.image_height as u32,
        );
        let input = GoalInput {
            first_contact: load_resized(&first_contact, w, h)?,
            contact_depth: load_resized(&depth, w, h)?,
            mass_g,
            texture,
            command_mm,
            lever_arm_mm,
            seed,
            samples: samples as usize,
        };
        let t = Instant::now();
        let goal = model.predict(&[input], steps)?;
        let Some(goal) = goal.into_iter().next() else {
            bail!("the model returned no goal");
        };
        std::fs::write(&out, goal.image.to_png()?)
            .with_context(|| format!("writing {}", out.display()))?;
        println!(
            "wrote {} ({}x{}) in {:.1} ms",
            out.display(),
            w,
            h,
            t.elapsed().as_secs_f64() * 1e3
        );
        Ok(())
    }
}
