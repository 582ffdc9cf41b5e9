//! `phytac-ldm`: train, run and evaluate Phy-LDM.
//!
//! ```text
//! phytac-ldm train all --data DIR --out models/weights     # VAE, then LDM, then eval
//! phytac-ldm train vae --data DIR --ckpt CKPT
//! phytac-ldm train ldm --data DIR --ckpt CKPT --out DIR
//! phytac-ldm predict --weights DIR --first-contact x.png --depth d.png --mass-g 16.7 --texture PLA --out goal.png
//! phytac-ldm eval --weights DIR --data DIR --split grasp --out DIR
//! phytac-ldm control --data DIR --real ../shared/data/phy-tac-sample --out models/weights
//! ```

mod common;
mod control;
mod eval;
mod friction_blind;
mod goal_decoder;
mod predict;
mod train;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    version,
    about = "Train, run and evaluate Phy-LDM (tactile goal prediction)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Train the networks.
    Train(train::Args),
    /// Train the servo's control encoder E_p, identify A0 and B0, measure
    /// the monotonicity of D on the test split (and a real data set), and
    /// write `control.json` and `control.safetensors` into `--out`.
    Control(control::Args),
    /// Predict one goal image.
    Predict(predict::Args),
    /// The image metrics a goal predictor could reach if it knew everything
    /// about each held-out grasp but the trial's friction (simulated data):
    /// the trajectory's own frame at 1.1·F_slip for the object's nominal μ,
    /// against the true goal.
    FrictionBlind(friction_blind::Args),
    /// Fine-tune the VAE's decoder on the goals the U-Net of `--weights`
    /// predicts for the training pairs of `--data` (best a data set the
    /// U-Net never trained on), against the true goals, and write a
    /// weights folder with that decoder; the U-Net, the encoder and every
    /// latent stay as they were.
    GoalDecoder(goal_decoder::Args),
    /// MAE, RMSE, PSNR and SSIM on a split, with baselines and an image grid.
    Eval(eval::Args),
}

fn main() -> Result<()> {
    phytac_models::compute::init_process()?;
    let cli = Cli::parse();
    // Every command is network work: run it on a compute worker, so the
    // parallel ops inside split in place.
    phytac_models::compute::run(|| dispatch(cli))
}

fn dispatch(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(args) => args.run(),
        Command::Control(args) => args.run(),
        Command::Predict(args) => args.run(),
        Command::FrictionBlind(args) => args.run(),
        Command::GoalDecoder(args) => args.run(),
        Command::Eval(args) => args.run(),
    }
}
