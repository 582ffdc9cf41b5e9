//! `phytac-ldm`: train, run and evaluate Phy-LDM.
//!
//! ```text
//! phytac-ldm train all --data DIR --out models/weights     # VAE, then LDM, then eval
//! phytac-ldm train vae --data DIR --ckpt CKPT
//! phytac-ldm train ldm --data DIR --ckpt CKPT --out DIR
//! phytac-ldm predict --weights DIR --first-contact x.png --depth d.png --mass-g 16.7 --texture PLA --out goal.png
//! phytac-ldm eval --weights DIR --data DIR --split grasp --out DIR
//! ```

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::Device;
use clap::{Parser, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use phytac_models::dataset::Dataset;
use phytac_models::ddim::Schedule;
use phytac_models::eval::{
    evaluate, grid_image, markdown, mean_target, EvalOptions, EvalReport, GridRow,
};
use phytac_models::phy_ldm::{
    read_config, save_weights, GoalInput, ModelConfig, PhyLdm, FORMAT_VERSION, UNET_FILE, VAE_FILE,
};
use phytac_models::tensors::{load_resized, TensorSet};
use phytac_models::train::{
    encode_set, latent_scale, train_ldm, train_vae, unet_from_tensors, vae_from_tensors,
    TrainOptions,
};
use phytac_models::unet::UNetConfig;
use phytac_models::vae::VaeConfig;

#[derive(Parser)]
#[command(
    version,
    about = "Train, run and evaluate Phy-LDM (tactile goal prediction)"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Clone, Copy, ValueEnum)]
enum Stage {
    /// The VAE only.
    Vae,
    /// The U-Net on a trained VAE checkpoint.
    Ldm,
    /// VAE, LDM, then evaluation on the test split; writes the weights folder.
    All,
}

#[derive(Clone, Copy, ValueEnum, PartialEq)]
enum SplitKind {
    /// Whole grasps (trials) held out: the paper's protocol.
    Grasp,
    /// Whole objects held out, one per category.
    Object,
    /// Both at once: one per category of objects held out, and a fraction
    /// of the other objects' grasps; evaluated as two test sets.
    Both,
}

#[derive(clap::Args, Clone)]
struct SplitArgs {
    /// How test data is held out.
    #[arg(long, value_enum, default_value = "both")]
    split: SplitKind,
    /// Fraction of grasps held out (grasp split).
    #[arg(long, default_value_t = 0.2)]
    test_fraction: f64,
    /// Seed of the split.
    #[arg(long, default_value_t = 1)]
    split_seed: u64,
    /// Explicit test trials by id (`Category/Object/trial`), overriding
    /// `--split`; everything else trains.
    #[arg(long, value_delimiter = ',')]
    test_trials: Vec<String>,
}

#[derive(Subcommand)]
enum Command {
    /// Train the networks.
    Train {
        #[arg(value_enum)]
        stage: Stage,
        /// Data set root (real or simulated layout).
        #[arg(long)]
        data: PathBuf,
        /// Checkpoint folder (resumed when present).
        #[arg(long, default_value = "out/ckpt")]
        ckpt: PathBuf,
        /// Weights folder to write (ldm and all).
        #[arg(long, default_value = "out/weights")]
        out: PathBuf,
        /// Model resolution WIDTHxHEIGHT; both multiples of 8.
        #[arg(long, default_value = "32x56")]
        resolution: String,
        #[command(flatten)]
        split: SplitArgs,
        /// VAE steps.
        #[arg(long, default_value_t = TrainOptions::vae().steps)]
        vae_steps: usize,
        /// VAE batch.
        #[arg(long, default_value_t = TrainOptions::vae().batch)]
        vae_batch: usize,
        /// U-Net steps.
        #[arg(long, default_value_t = TrainOptions::ldm().steps)]
        ldm_steps: usize,
        /// U-Net batch.
        #[arg(long, default_value_t = TrainOptions::ldm().batch)]
        ldm_batch: usize,
        /// Peak learning rate of the VAE (lower it for fine-tuning).
        #[arg(long, default_value_t = TrainOptions::vae().lr)]
        vae_lr: f64,
        /// Peak learning rate of the U-Net.
        #[arg(long, default_value_t = TrainOptions::ldm().lr)]
        ldm_lr: f64,
        /// Evaluate every n-th test pair after training (all).
        #[arg(long, default_value_t = 4)]
        eval_stride: usize,
        /// Start from this weights folder (fine-tuning): its architecture,
        /// texture vocabulary and latent scale are kept.
        #[arg(long)]
        init: Option<PathBuf>,
    },
    /// Predict one goal image.
    Predict {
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
        #[arg(long, default_value_t = 20)]
        steps: usize,
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output PNG.
        #[arg(long, default_value = "goal.png")]
        out: PathBuf,
    },
    /// Metrics of DESIGN §9 on a split, with baselines and an image grid.
    Eval {
        #[arg(long, default_value = "models/weights")]
        weights: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[command(flatten)]
        split: SplitArgs,
        #[arg(long, default_value_t = 20)]
        steps: usize,
        /// Evaluate every n-th test pair.
        #[arg(long, default_value_t = 1)]
        stride: usize,
        /// Output folder (metrics.json, metrics.md, grid.png).
        #[arg(long, default_value = "out/eval")]
        out: PathBuf,
        /// Also record the reports in the weights' `phy_ldm.json` (under
        /// `training.test_metrics`), replacing earlier ones of the same
        /// test set.
        #[arg(long)]
        record: bool,
    },
}

fn bar(msg: &str) -> ProgressBar {
    let pb = ProgressBar::new(0);
    pb.set_style(
        ProgressStyle::with_template(
            "{prefix:>10} [{bar:30}] {pos}/{len} {per_sec} eta {eta} {msg}",
        )
        .unwrap_or_else(|_| ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    pb.set_prefix(msg.to_string());
    pb
}

fn parse_resolution(s: &str) -> Result<(usize, usize)> {
    let (w, h) = s
        .split_once('x')
        .with_context(|| format!("resolution {s:?} is not WIDTHxHEIGHT"))?;
    let (w, h): (usize, usize) = (w.parse()?, h.parse()?);
    if w == 0 || h == 0 || w % 8 != 0 || h % 8 != 0 {
        bail!("resolution {w}x{h}: both sides must be positive multiples of 8");
    }
    Ok((w, h))
}

/// A data set split: training trials and named test sets of trials.
struct Split {
    train: Vec<usize>,
    tests: Vec<(String, Vec<usize>)>,
    description: String,
}

fn split(ds: &Dataset, args: &SplitArgs) -> Result<Split> {
    if !args.test_trials.is_empty() {
        let mut test = Vec::new();
        for id in &args.test_trials {
            let i = ds
                .trials
                .iter()
                .position(|t| &t.id() == id)
                .with_context(|| format!("no trial {id} in {}", ds.root.display()))?;
            test.push(i);
        }
        let train = (0..ds.trials.len()).filter(|i| !test.contains(i)).collect();
        return Ok(Split {
            train,
            tests: vec![("trials".into(), test)],
            description: format!("explicit test trials {:?}", args.test_trials),
        });
    }
    let grasp = |ds: &Dataset| ds.split_by_grasp(args.test_fraction, args.split_seed);
    let grasp_desc = format!(
        "by grasp (test fraction {}, seed {})",
        args.test_fraction, args.split_seed
    );
    Ok(match args.split {
        SplitKind::Grasp => {
            let (train, test) = grasp(ds);
            Split {
                train,
                tests: vec![("grasp".into(), test)],
                description: grasp_desc,
            }
        }
        SplitKind::Object => {
            let (train, test, held) = ds.split_by_object(1, args.split_seed);
            Split {
                train,
                tests: vec![("object".into(), test)],
                description: format!("by object (seed {}): held out {held:?}", args.split_seed),
            }
        }
        SplitKind::Both => {
            // One training set serves both protocols: the held-out objects'
            // trials and the held-out grasps of the other objects are both
            // outside it.
            let (_, object_test, held) = ds.split_by_object(1, args.split_seed);
            let (_, grasp_test) = grasp(ds);
            let grasp_test: Vec<usize> = grasp_test
                .into_iter()
                .filter(|i| !object_test.contains(i))
                .collect();
            let train = (0..ds.trials.len())
                .filter(|i| !object_test.contains(i) && !grasp_test.contains(i))
                .collect();
            Split {
                train,
                tests: vec![("grasp".into(), grasp_test), ("object".into(), object_test)],
                description: format!(
                    "{grasp_desc} and by object (seed {}): held out {held:?}",
                    args.split_seed
                ),
            }
        }
    })
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    match cli.command {
        Command::Train {
            stage,
            data,
            ckpt,
            out,
            resolution,
            split: split_args,
            vae_steps,
            vae_batch,
            ldm_steps,
            ldm_batch,
            vae_lr,
            ldm_lr,
            eval_stride,
            init,
        } => {
            let t_all = Instant::now();
            let init_config = init.as_deref().map(read_config).transpose()?;
            let (w, h) = parse_resolution(&resolution)?;
            let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
            let sp = split(&ds, &split_args)?;
            let train_idx = sp.train.clone();
            let split_desc = sp.description.clone();
            println!(
                "{}: {} trials ({} train; test {}; {split_desc})",
                data.display(),
                ds.trials.len(),
                train_idx.len(),
                sp.tests
                    .iter()
                    .map(|(n, t)| format!("{n}: {}", t.len()))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            let t = Instant::now();
            let train = TensorSet::load(&ds, &train_idx, w, h)?;
            println!(
                "decoded {} images for {} training pairs at {w}x{h} in {:.1} s",
                train.images.len(),
                train.pairs.len(),
                t.elapsed().as_secs_f64()
            );
            let vae_cfg = init_config
                .as_ref()
                .map_or_else(VaeConfig::default, |c| c.vae.clone());
            if let Some(c) = &init_config {
                if (c.image_width, c.image_height) != (w, h) {
                    bail!(
                        "--init weights are {}x{}, --resolution is {w}x{h}",
                        c.image_width,
                        c.image_height
                    );
                }
            }
            let vae_init = init.as_ref().map(|d| d.join(VAE_FILE));
            let unet_init = init.as_ref().map(|d| d.join(UNET_FILE));
            let mut vae_opts = TrainOptions::vae();
            vae_opts.steps = vae_steps;
            vae_opts.batch = vae_batch;
            vae_opts.lr = vae_lr;
            vae_opts.warmup = vae_opts.warmup.min(vae_steps / 5);
            let (vae, _vm, vae_ema, vae_report) = if matches!(stage, Stage::Vae | Stage::All) {
                let pb = bar("VAE");
                let r = train_vae(
                    &train,
                    vae_cfg.clone(),
                    &vae_opts,
                    &ckpt,
                    vae_init.as_deref(),
                    &pb,
                )?;
                pb.finish();
                println!(
                    "VAE: {} steps in {:.0} s, {:.1} samples/s, loss {:.4} → {:.4}",
                    r.3.steps_run,
                    r.3.seconds,
                    r.3.samples_per_second,
                    r.3.first_loss,
                    r.3.final_loss
                );
                r
            } else {
                // Restores the finished checkpoint; no step is left to run.
                train_vae(
                    &train,
                    vae_cfg.clone(),
                    &vae_opts,
                    &ckpt,
                    vae_init.as_deref(),
                    &ProgressBar::hidden(),
                )?
            };
            drop(vae);
            if matches!(stage, Stage::Vae) {
                return Ok(());
            }
            let vae_tensors = vae_ema.tensors();
            let frozen = vae_from_tensors(vae_tensors.clone(), vae_cfg.clone())?;
            let scale = match &init_config {
                Some(c) => c.latent_scale,
                None => latent_scale(&frozen, &train)?,
            };
            println!("latent scale {scale:.4}");
            let pb = bar("encode");
            let latents = encode_set(&frozen, &train, scale, &pb)?;
            pb.finish();
            let unet_cfg = init_config.as_ref().map_or_else(
                || UNetConfig {
                    latent_channels: vae_cfg.latent_channels,
                    ..UNetConfig::with_textures(&train.textures())
                },
                |c| c.unet.clone(),
            );
            let timesteps = 1000;
            let schedule = Schedule::cosine(timesteps);
            let mut ldm_opts = TrainOptions::ldm();
            ldm_opts.steps = ldm_steps;
            ldm_opts.batch = ldm_batch;
            ldm_opts.lr = ldm_lr;
            ldm_opts.warmup = ldm_opts.warmup.min(ldm_steps / 5);
            let pb = bar("LDM");
            let (_unet, _um, unet_ema, ldm_report) = train_ldm(
                &train,
                &latents,
                unet_cfg.clone(),
                &schedule,
                &ldm_opts,
                &ckpt,
                unet_init.as_deref(),
                &pb,
            )?;
            pb.finish();
            println!(
                "LDM: {} steps in {:.0} s, {:.1} samples/s, loss {:.4} → {:.4}",
                ldm_report.steps_run,
                ldm_report.seconds,
                ldm_report.samples_per_second,
                ldm_report.first_loss,
                ldm_report.final_loss
            );
            let unet_tensors = unet_ema.tensors();
            let mut config = ModelConfig {
                format_version: FORMAT_VERSION,
                image_width: w,
                image_height: h,
                vae: vae_cfg.clone(),
                unet: unet_cfg.clone(),
                latent_scale: scale,
                timesteps,
                training: serde_json::json!({
                    "data": data.display().to_string(),
                    "trials": ds.trials.len(),
                    "train_trials": train_idx.len(),
                    "test_trials": sp.tests.iter().map(|(n, t)| (n.clone(), t.len())).collect::<std::collections::BTreeMap<_, _>>(),
                    "train_pairs": train.pairs.len(),
                    "split": split_desc,
                    "vae_options": vae_opts,
                    "vae_report": vae_report,
                    "ldm_options": ldm_opts,
                    "ldm_report": ldm_report,
                    "machine": format!("{} threads", rayon::current_num_threads()),
                    "init": init.as_ref().map(|p| p.display().to_string()),
                }),
            };
            let unet = unet_from_tensors(unet_tensors.clone(), unet_cfg)?;
            let model = PhyLdm::from_parts(config.clone(), frozen, unet, &Device::Cpu);
            let opts = EvalOptions {
                steps: 20,
                batch: 32,
                stride: eval_stride,
                grid_rows: 4,
            };
            for (name, report) in evaluate_tests(&model, &ds, &sp, &train, opts, &out, "eval-")? {
                config.training["test_metrics"][name] = serde_json::to_value(&report)?;
            }
            config.training["test_eval_stride"] = serde_json::json!(eval_stride);
            config.training["total_seconds"] = serde_json::json!(t_all.elapsed().as_secs_f64());
            save_weights(&out, &config, &vae_tensors, &unet_tensors)?;
            println!(
                "wrote {} in {:.0} s total",
                out.display(),
                t_all.elapsed().as_secs_f64()
            );
        }
        Command::Predict {
            weights,
            first_contact,
            depth,
            mass_g,
            texture,
            command_mm,
            steps,
            seed,
            out,
        } => {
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
                seed,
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
        }
        Command::Eval {
            weights,
            data,
            split: split_args,
            steps,
            stride,
            out,
            record,
        } => {
            let model = PhyLdm::load(&weights, &Device::Cpu)?;
            let mut config = model.config.clone();
            let (w, h) = (model.config.image_width, model.config.image_height);
            let ds = Dataset::open(&data).with_context(|| format!("opening {}", data.display()))?;
            let sp = split(&ds, &split_args)?;
            let train = TensorSet::load(&ds, &sp.train, w, h)?;
            println!("{}: {} train trials", sp.description, sp.train.len());
            let opts = EvalOptions {
                steps,
                batch: 32,
                stride,
                grid_rows: 4,
            };
            for (name, report) in evaluate_tests(&model, &ds, &sp, &train, opts, &out, "")? {
                config.training["test_metrics"][name] = serde_json::to_value(&report)?;
            }
            if record {
                config.training["test_eval_stride"] = serde_json::json!(stride);
                config.training["test_eval_sampler"] = serde_json::json!(format!(
                    "DDIM {steps} steps from t = {}",
                    model.schedule.start_timestep()
                ));
                let path = weights.join(phytac_models::phy_ldm::CONFIG_FILE);
                std::fs::write(&path, serde_json::to_vec_pretty(&config)?)
                    .with_context(|| format!("writing {}", path.display()))?;
                println!("recorded the metrics in {}", path.display());
            }
            println!("wrote {}", out.display());
        }
    }
    Ok(())
}

/// Evaluates every non-empty test set of a split, printing its table and
/// writing its files to `out/<prefix><name>`; the mean training x_s is the
/// trivial baseline.
fn evaluate_tests(
    model: &PhyLdm,
    ds: &Dataset,
    sp: &Split,
    train: &TensorSet,
    opts: EvalOptions,
    out: &Path,
    prefix: &str,
) -> Result<Vec<(String, EvalReport)>> {
    let (w, h) = (model.config.image_width, model.config.image_height);
    let mean_x_s = mean_target(train);
    let mut reports = Vec::new();
    for (name, test_idx) in sp.tests.iter().filter(|(_, t)| !t.is_empty()) {
        let test = TensorSet::load(ds, test_idx, w, h)?;
        let pb = bar(&format!("eval {name}"));
        let (report, grid) = evaluate(model, &test, &mean_x_s, opts, &pb)?;
        pb.finish();
        println!(
            "test set {name} ({} trials):\n{}",
            test_idx.len(),
            markdown(&report)
        );
        write_eval(&out.join(format!("{prefix}{name}")), &report, &grid)?;
        reports.push((name.clone(), report));
    }
    Ok(reports)
}

fn write_eval(dir: &Path, report: &EvalReport, grid: &[GridRow]) -> Result<()> {
    std::fs::create_dir_all(dir)?;
    std::fs::write(dir.join("metrics.json"), serde_json::to_vec_pretty(report)?)?;
    std::fs::write(dir.join("metrics.md"), markdown(report))?;
    if let Some(img) = grid_image(grid, 3) {
        std::fs::write(dir.join("grid.png"), img.to_png()?)?;
    }
    Ok(())
}
