//! `phytac-client`: command-line client of the phytac service.

use std::path::PathBuf;

use anyhow::{bail, Context};
use clap::{Parser, Subcommand};
use phytac_client::{inproc::InProcessServer, mesh::Mesh, rank, shapes};
use phytac_proto::v1::{phytac_client::PhytacClient, SamplerOptions};

#[derive(Parser)]
#[command(
    name = "phytac-client",
    version,
    about = "Client of the phytac grasping service."
)]
struct Cli {
    /// Server URL, e.g. http://127.0.0.1:50051. Without it an in-process
    /// server is started on a loopback port.
    #[arg(long, global = true, env = "PHYTAC_SERVER")]
    server: Option<String>,
    #[command(subcommand)]
    command: Command,
}

/// The sensor a data set is rendered with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
enum SensorChoice {
    /// The original Lambert sensor.
    Original,
    /// Fitted to the real sample, randomised per trial over the fit's
    /// spread.
    Calibrated,
    /// Fitted to the real sample, as fitted.
    CalibratedFixed,
}

#[derive(Subcommand)]
enum Command {
    /// Rank grasps on a mesh file or a built-in shape and print every term.
    Rank {
        /// OBJ, STL or PLY file.
        #[arg(long, conflicts_with = "shape")]
        mesh: Option<PathBuf>,
        /// Multiplier from the file's units to mm (0.001 → 1000 for metres).
        #[arg(long, default_value_t = 1.0)]
        scale: f64,
        /// Built-in shape: box, sphere, cylinder, screw.
        #[arg(long, default_value = "screw")]
        shape: String,
        /// N: candidates to rank (default min(4, sampled)).
        #[arg(long)]
        top_n: Option<u32>,
        /// Candidates the server samples.
        #[arg(long, default_value_t = 16)]
        samples: u32,
        /// Sampler friction coefficient.
        #[arg(long, default_value_t = 0.5)]
        friction: f64,
        /// Sampler seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Write the contact-depth PNGs of every ranked candidate here.
        #[arg(long)]
        out: Option<PathBuf>,
    },
    /// Predict the tactile goal (PredictTactileGoal) of one first-contact
    /// frame and write it as a PNG.
    Goal(GoalArgs),
    /// One Phy-Tac grasp of a simulated object end to end: RankGrasps, close
    /// to first contact, PredictTactileGoal, ServoStep at 40 Hz until HOLD,
    /// lift. Prints D per frame and the outcome; writes the frames, the goal
    /// and a plot of D.
    Demo {
        /// Library object (e.g. Apple, Screw1, BreadRoll, Carrot).
        #[arg(long, default_value = "Apple")]
        object: String,
        #[command(flatten)]
        episode: EpisodeArgs,
        /// Output folder.
        #[arg(long, default_value = "out/demo")]
        out: PathBuf,
    },
    /// Many closed-loop grasps over the four categories: HOLD rate, frames
    /// to HOLD, final force against F_slip, outcomes.
    ServoEval {
        /// Grasps in all (spread evenly over the categories).
        #[arg(long, default_value_t = 100)]
        grasps: usize,
        #[command(flatten)]
        episode: EpisodeArgs,
        /// Output folder.
        #[arg(long, default_value = "out/servo_eval")]
        out: PathBuf,
    },
    /// The grasp experiment: planner only, fixed force, Phy-Tac with the
    /// paper's blind lift and with the slip-aware lift, and the true goal,
    /// on the same trials; SuG / StG / FOSG per category, bar charts, and
    /// what the ranking is worth (docs/grasp_experiment.md).
    GraspExperiment {
        /// Attempts per category and method.
        #[arg(long, default_value_t = 50)]
        attempts: usize,
        /// (a)'s squeeze past first contact, mm.
        #[arg(long, default_value_t = 0.5)]
        squeeze_mm: f64,
        /// Also run (c) and (d) with δ = 1 (the planner's order).
        #[arg(long)]
        delta_ablation: bool,
        /// Also run (d) without the lift's anticipatory margin, with it
        /// raised at the lift's first frame instead of in a preload, with
        /// it kept after the acceleration, and with stop 41's 10 % kept.
        #[arg(long)]
        margin_ablation: bool,
        #[command(flatten)]
        episode: EpisodeArgs,
        /// Output folder.
        #[arg(long, default_value = "out/grasp_experiment")]
        out: PathBuf,
    },
    /// Generate the simulated physics-conditioned data set (docs/simulator.md, "The data set").
    Dataset {
        /// Output folder.
        #[arg(long)]
        out: PathBuf,
        /// Master seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Tactile image size, WxH (native 400x700).
        #[arg(long, default_value = "100x175", value_parser = parse_resolution)]
        resolution: (u32, u32),
        /// Objects: library names (e.g. Apple Screw1) or object files
        /// (`key = value`, see the docs of ObjectSpec::from_file). Default:
        /// the 34-object library.
        #[arg(long, num_args = 1..)]
        objects: Vec<String>,
        /// An external mesh (OBJ, STL, PLY) to add as an object; needs
        /// --mass-g and --material.
        #[arg(long, requires_all = ["mass_g", "material"])]
        mesh: Option<PathBuf>,
        /// Mass of --mesh, g.
        #[arg(long)]
        mass_g: Option<f64>,
        /// Material label of --mesh.
        #[arg(long)]
        material: Option<String>,
        /// Multiplier from --mesh's units to mm.
        #[arg(long, default_value_t = 1.0)]
        mesh_scale: f64,
        /// Stable grasps in all.
        #[arg(long, default_value_t = 306)]
        grasps: usize,
        /// Worker threads (default: all cores).
        #[arg(long)]
        threads: Option<usize>,
        /// The sensor that renders the frames: `original` (the Lambert
        /// model every data set before the fit used), `calibrated` (fitted
        /// to the real sample, randomised per trial over the fit's spread)
        /// or `calibrated-fixed` (the fit itself).
        #[arg(long, value_enum, default_value_t = SensorChoice::Original)]
        sensor: SensorChoice,
    },
    /// Many clients at once: N servo sessions streaming frames at a rate,
    /// M goal and K rank clients calling back to back; prints throughput,
    /// p50 / p99 / max, missed periods and errors by code per RPC, and the
    /// server's threads and RSS when it runs on this machine.
    Load(LoadArgs),
    /// Fit the simulated sensor (gel spread, optics, the real screw's
    /// thread) to one real trial along its own gripper log, validate on a
    /// held-out trial against the original sensor, and write the report,
    /// the calibration and a figure.
    FitSensor {
        /// Output folder (sensor_fit.md, .json, .png).
        #[arg(long, default_value = "out/sensor_fit")]
        out: PathBuf,
        /// The real sample.
        #[arg(
            long,
            env = "PHYTAC_SAMPLE_DIR",
            default_value = "../shared/data/phy-tac-sample"
        )]
        sample: PathBuf,
        /// The trial fitted.
        #[arg(long, default_value = "Tool/Screw1/1")]
        fit_trial: String,
        /// The trial held out.
        #[arg(long, default_value = "Tool/Screw1/2")]
        validate_trial: String,
        /// Random starts.
        #[arg(long, default_value_t = 8)]
        restarts: usize,
        /// Cost evaluations per start.
        #[arg(long, default_value_t = 3000)]
        evaluations: usize,
        /// Every n-th frame is used.
        #[arg(long, default_value_t = 12)]
        stride: u32,
        /// Seed of the starts.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Also write the calibration the simulator loads here (the
        /// shipped one is client/src/calibrate/sensor_calibration.json).
        #[arg(long)]
        calibration_out: Option<PathBuf>,
    },
    /// Render the simulated Screw1 under the original and the calibrated
    /// sensor beside a real frame of the sample.
    Compare {
        /// Output folder.
        #[arg(long, default_value = "out/compare")]
        out: PathBuf,
        /// The real sample (folder holding Tool/Screw1).
        #[arg(
            long,
            env = "PHYTAC_SAMPLE_DIR",
            default_value = "../shared/data/phy-tac-sample"
        )]
        sample: PathBuf,
    },
}

/// Goal prediction's arguments.
#[derive(clap::Args)]
struct GoalArgs {
    /// First-contact tactile frame (PNG or JPEG, any size).
    #[arg(long)]
    first_contact: PathBuf,
    /// The finger's contact-depth image (PNG, any size).
    #[arg(long)]
    depth: PathBuf,
    /// Object mass, g.
    #[arg(long)]
    mass_g: f64,
    /// Material label (unknown labels map to <unk>).
    #[arg(long, default_value = "")]
    texture: String,
    /// Lever arm of the centre of mass about the closing axis, mm
    /// (RankGrasps' `lever_arm_mm`); unset means unknown.
    #[arg(long)]
    lever_arm_mm: Option<f64>,
    /// DDIM steps (default: the server's).
    #[arg(long)]
    steps: Option<u32>,
    /// Draws averaged into the goal (default: the server's).
    #[arg(long)]
    samples: Option<u32>,
    /// Seed of the initial noise.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Output PNG of the goal image.
    #[arg(long, default_value = "out/goal.png")]
    out: PathBuf,
}

/// `phytac-client load`.
#[derive(clap::Args)]
struct LoadArgs {
    /// Servo sessions streaming at once.
    #[arg(long, default_value_t = 16)]
    servo: usize,
    /// Frames per second per session.
    #[arg(long, default_value_t = 40.0)]
    rate_hz: f64,
    /// Frame encoding.
    #[arg(long, value_enum, default_value_t = phytac_client::load::Encoding::Png)]
    encoding: phytac_client::load::Encoding,
    /// Frame size WxH sent (default: the source's own, 400x700).
    #[arg(long, value_parser = parse_resolution)]
    size: Option<(u32, u32)>,
    /// Frames replayed: the real sample's trial, or a synthetic imprint.
    #[arg(long, value_enum, default_value_t = phytac_client::load::FrameSource::Real)]
    frames: phytac_client::load::FrameSource,
    /// Goal clients calling PredictTactileGoal back to back.
    #[arg(long, default_value_t = 0)]
    goal: usize,
    /// Draws per goal (default: the server's).
    #[arg(long)]
    goal_samples: Option<u32>,
    /// Rank clients calling RankGrasps back to back.
    #[arg(long, default_value_t = 0)]
    rank: usize,
    /// Seconds counted.
    #[arg(long, default_value_t = 10.0)]
    duration_s: f64,
    /// Seconds before counting starts.
    #[arg(long, default_value_t = 1.0)]
    warmup_s: f64,
    /// HTTP/2 connections the clients share, round robin (a robot cell
    /// has one per controller).
    #[arg(long, default_value_t = 8)]
    connections: usize,
    /// The server's process id, to sample its threads and RSS (default:
    /// this process when the server runs in it).
    #[arg(long)]
    server_pid: Option<u32>,
    /// Also write the report as JSON here.
    #[arg(long)]
    json: Option<PathBuf>,
}

/// Settings shared by `demo` and `servo-eval`.
#[derive(clap::Args)]
struct EpisodeArgs {
    /// Seed of the trial (poses, friction, lift, noise).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// DDIM steps of the goal (default: the server's).
    #[arg(long)]
    steps: Option<u32>,
    /// Draws averaged into the predicted goal (default: the server's).
    #[arg(long)]
    samples: Option<u32>,
    /// Servo toward the simulator's true frame at 1.1·F_slip instead of the
    /// predicted goal (separates the servo from the goal model).
    #[arg(long)]
    oracle_goal: bool,
    /// Servo toward that true frame put through the VAE and goal decoding
    /// of the goal model in this weights folder (what a perfect diffusion
    /// model would predict), computed in the client.
    #[arg(long, conflicts_with = "oracle_goal")]
    oracle_through_vae: Option<PathBuf>,
    /// Predict the goal again from the servo's frame once D first falls to
    /// this (predicted goals only).
    #[arg(long)]
    refresh_goal_below: Option<f64>,
    /// Leave PredictTactileGoal's lever arm unset (the model's "unknown"),
    /// instead of RankGrasps' estimate: the ablation of that input.
    #[arg(long)]
    no_lever_arm: bool,
    /// Tactile image size, WxH (native 400x700).
    #[arg(long, default_value = "100x175", value_parser = parse_resolution)]
    resolution: (u32, u32),
    /// The lift: `slip-aware` (the server watches the lift's frames and
    /// tightens on slip) or `blind` (the paper's: the opening is kept).
    #[arg(long, value_enum, default_value_t = LiftArg::SlipAware)]
    lift: LiftArg,
    /// ServoOptions.lift_margin: grip force added before the lift (at the
    /// first PRELOAD frame), as a fraction (default: the server's).
    #[arg(long)]
    lift_margin: Option<f64>,
    /// ServoOptions.lift_margin_kept: share of that raise kept once the
    /// arm's acceleration is over (1: never relaxed; default: the
    /// server's).
    #[arg(long)]
    lift_margin_kept: Option<f64>,
    /// ServoOptions.tighten_ratio: grip force added by one slip
    /// tightening, as a fraction (default: the server's).
    #[arg(long)]
    tighten_ratio: Option<f64>,
    /// Send each grasp a force limit (ServoOptions.max_force_n) of this
    /// share of the object's damage force, as a robot that knows its
    /// objects' crush forces would (default: none sent).
    #[arg(long)]
    known_damage_share: Option<f64>,
    /// PRELOAD frames between HOLD's settling and the lift (0: lift
    /// straight from HOLD; the raise then comes at the lift's first frame).
    #[arg(long, default_value_t = 6)]
    preload_frames: u32,
    /// Frames the lift coasts at constant speed after its acceleration
    /// (default: the lift plan's).
    #[arg(long)]
    coast_frames: Option<u32>,
    /// The sensor the servo's finger renders with: `original` (Lambert)
    /// or `calibrated` (the fit to the real sample, the left pad's optics;
    /// `calibrated-fixed` is the same here: episodes do not randomise).
    /// Use the sensor the goal model was trained on.
    #[arg(long, value_enum, default_value_t = SensorChoice::Original)]
    sensor: SensorChoice,
}

/// The lift policy asked of the server.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
enum LiftArg {
    SlipAware,
    Blind,
}

impl EpisodeArgs {
    fn config(&self) -> anyhow::Result<phytac_client::episode::EpisodeConfig> {
        use phytac_client::episode::{EpisodeConfig, GoalSource};
        let d = EpisodeConfig::default();
        let goal = match (&self.oracle_through_vae, self.oracle_goal) {
            (Some(dir), _) => GoalSource::OracleThroughVae(std::sync::Arc::new(
                phytac_models::phy_ldm::PhyLdm::load(dir, &candle_core::Device::Cpu)
                    .with_context(|| format!("loading the goal model from {}", dir.display()))?,
            )),
            (None, true) => GoalSource::Oracle,
            (None, false) => GoalSource::Predicted,
        };
        let base = phytac_client::sim::sensor::SensorParams {
            width: self.resolution.0,
            height: self.resolution.1,
            ..d.sensor
        };
        let sensor = match self.sensor {
            SensorChoice::Original => base,
            SensorChoice::Calibrated | SensorChoice::CalibratedFixed => {
                phytac_client::calibrate::shipped::SensorCalibration::shipped()?.sensor("L", &base)
            }
        };
        Ok(EpisodeConfig {
            sensor,
            ddim_steps: self.steps,
            goal_samples: self.samples,
            refresh_goal_below: self.refresh_goal_below,
            pass_lever_arm: !self.no_lever_arm,
            goal,
            lift_margin: self.lift_margin,
            lift_margin_kept: self.lift_margin_kept,
            tighten_ratio: self.tighten_ratio,
            known_damage_share: self.known_damage_share,
            preload_frames: self.preload_frames,
            lift: phytac_client::episode::LiftPlan {
                coast: self.coast_frames.unwrap_or(d.lift.coast),
                ..d.lift
            },
            lift_policy: match self.lift {
                LiftArg::SlipAware => phytac_proto::v1::LiftPolicy::SlipAware,
                LiftArg::Blind => phytac_proto::v1::LiftPolicy::Blind,
            },
            ..d
        })
    }
}

fn parse_resolution(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or("expected WxH, e.g. 100x175")?;
    let w: u32 = w.parse().map_err(|_| format!("bad width {w:?}"))?;
    let h: u32 = h.parse().map_err(|_| format!("bad height {h:?}"))?;
    if !(8..=2048).contains(&w) || !(8..=2048).contains(&h) {
        return Err("width and height must lie in 8..=2048".into());
    }
    Ok((w, h))
}

fn main() -> anyhow::Result<()> {
    phytac_models::compute::init_process()?;
    let cli = Cli::parse();
    match cli.command {
        Command::Dataset {
            out,
            seed,
            resolution,
            objects,
            mesh,
            mass_g,
            material,
            mesh_scale,
            grasps,
            threads,
            sensor,
        } => {
            let sensor_model = match sensor {
                SensorChoice::Original => phytac_client::sim::dataset::SensorModel::Fixed,
                SensorChoice::Calibrated | SensorChoice::CalibratedFixed => {
                    phytac_client::sim::dataset::SensorModel::Calibrated {
                        calibration: Box::new(
                            phytac_client::calibrate::shipped::SensorCalibration::shipped()?,
                        ),
                        randomise: sensor == SensorChoice::Calibrated,
                    }
                }
            };
            let external = match (mesh, mass_g, material) {
                (Some(path), Some(mass_g), Some(material)) => Some(
                    phytac_client::commands::external_object(&path, mesh_scale, mass_g, &material)?,
                ),
                _ => None,
            };
            phytac_client::commands::dataset(phytac_client::commands::DatasetRequest {
                out: &out,
                seed,
                resolution,
                objects: &objects,
                external,
                grasps,
                threads,
                sensor_model,
            })
        }
        Command::Compare { out, sample } => phytac_client::commands::compare(&out, &sample),
        Command::FitSensor {
            out,
            sample,
            fit_trial,
            validate_trial,
            restarts,
            evaluations,
            stride,
            seed,
            calibration_out,
        } => phytac_client::commands::fit_sensor(
            &phytac_client::calibrate::report::FitConfig {
                sample,
                fit_trial,
                validate_trial,
                stride,
                restarts,
                evaluations,
                seed,
                ..Default::default()
            },
            &out,
            calibration_out.as_deref(),
        ),
        command => tokio::runtime::Runtime::new()?.block_on(run_rpc(cli.server, command)),
    }
}

async fn run_rpc(server: Option<String>, command: Command) -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let local = match &server {
        Some(_) => None,
        None => Some(
            InProcessServer::start_default()
                .await
                .context("starting the in-process server")?,
        ),
    };
    let url = server
        .clone()
        .or_else(|| local.as_ref().map(InProcessServer::url))
        .unwrap_or_default();
    let mut client = PhytacClient::connect(url.clone())
        .await
        .with_context(|| format!("connecting to {url}"))?
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    match command {
        Command::Rank {
            mesh,
            scale,
            shape,
            top_n,
            samples,
            friction,
            seed,
            out,
        } => {
            let mesh = match mesh {
                Some(p) => Mesh::load(&p, scale)?,
                None => match shapes::built_in(&shape) {
                    Some(m) => m,
                    None => bail!(
                        "unknown shape {shape:?}; built-in shapes: {}",
                        shapes::NAMES.join(", ")
                    ),
                },
            };
            let req = rank::mesh_request(
                &mesh,
                SamplerOptions {
                    num_candidates: samples,
                    friction,
                    max_width_mm: 0.0,
                    seed,
                },
                top_n,
            );
            let resp = client
                .rank_grasps(req)
                .await
                .map_err(|s| anyhow::anyhow!("RankGrasps failed: {}: {}", s.code(), s.message()))?
                .into_inner();
            print!("{}", rank::format_table(&resp));
            if let Some(dir) = out {
                let written = rank::write_depth_images(&resp, &dir)?;
                println!(
                    "wrote {} contact-depth images to {}",
                    written.len(),
                    dir.display()
                );
            }
        }
        Command::Goal(args) => {
            let read =
                |p: &PathBuf| std::fs::read(p).with_context(|| format!("reading {}", p.display()));
            let encoded = |bytes| {
                Some(phytac_proto::v1::Image {
                    data: Some(phytac_proto::v1::image::Data::Encoded(bytes)),
                })
            };
            let req = phytac_proto::v1::PredictTactileGoalRequest {
                first_contact: encoded(read(&args.first_contact)?),
                contact_depth: encoded(read(&args.depth)?),
                mass_g: args.mass_g,
                texture: args.texture,
                lever_arm_mm: args.lever_arm_mm,
                ddim_steps: args.steps,
                samples: args.samples,
                seed: args.seed,
                ..Default::default()
            };
            let t = std::time::Instant::now();
            let resp = client
                .predict_tactile_goal(req)
                .await
                .map_err(|s| {
                    anyhow::anyhow!("PredictTactileGoal failed: {}: {}", s.code(), s.message())
                })?
                .into_inner();
            let ms = t.elapsed().as_secs_f64() * 1e3;
            let Some(goal) = resp.goal else {
                bail!("the server returned no goal image");
            };
            let img = phytac_image::RgbImage::new(goal.width, goal.height, goal.data)?;
            if let Some(dir) = args.out.parent() {
                std::fs::create_dir_all(dir)?;
            }
            std::fs::write(&args.out, img.to_png()?)
                .with_context(|| format!("writing {}", args.out.display()))?;
            let steps = args
                .steps
                .map_or_else(|| "the server's default".to_string(), |n| n.to_string());
            println!(
                "goal {}x{} written to {} ({ms:.0} ms, {steps} DDIM steps)",
                img.width,
                img.height,
                args.out.display(),
            );
        }
        Command::Demo {
            object,
            episode,
            out,
        } => {
            phytac_client::demo::demo(&mut client, &object, episode.seed, episode.config()?, &out)
                .await?;
        }
        Command::ServoEval {
            grasps,
            episode,
            out,
        } => {
            phytac_client::demo::servo_eval(
                &mut client,
                grasps,
                episode.seed,
                episode.config()?,
                &out,
            )
            .await?;
        }
        Command::GraspExperiment {
            attempts,
            squeeze_mm,
            delta_ablation,
            margin_ablation,
            episode,
            out,
        } => {
            let cfg = phytac_client::experiment::ExperimentConfig {
                attempts,
                seed: episode.seed,
                episode: episode.config()?,
                squeeze_mm,
                delta_ablation,
                margin_ablation,
            };
            phytac_client::experiment::run_experiment(&mut client, &cfg, &out).await?;
        }
        Command::Load(args) => {
            let mut channels = Vec::new();
            for _ in 0..args.connections.max(1) {
                channels.push(
                    tonic::transport::Channel::from_shared(url.clone())?
                        .connect()
                        .await
                        .with_context(|| format!("connecting to {url}"))?,
                );
            }
            let cfg = phytac_client::load::LoadConfig {
                servo_sessions: args.servo,
                rate_hz: args.rate_hz,
                encoding: args.encoding,
                size: args.size,
                frames: args.frames,
                goal_clients: args.goal,
                goal_samples: args.goal_samples,
                rank_clients: args.rank,
                duration: std::time::Duration::from_secs_f64(args.duration_s.max(0.1)),
                warmup: std::time::Duration::from_secs_f64(args.warmup_s.max(0.0)),
                server_pid: args
                    .server_pid
                    .or_else(|| local.as_ref().map(|_| std::process::id())),
            };
            let report = phytac_client::load::run(channels, cfg).await?;
            print!("{}", phytac_client::load::format_report(&report));
            if local.is_some() && args.server_pid.is_none() {
                println!(
                    "(the server ran in this process: its threads and RSS include the load's own)"
                );
            }
            if let Some(path) = args.json {
                if let Some(dir) = path.parent() {
                    std::fs::create_dir_all(dir)?;
                }
                std::fs::write(&path, serde_json::to_vec_pretty(&report)?)
                    .with_context(|| format!("writing {}", path.display()))?;
                println!("report written to {}", path.display());
            }
        }
        Command::Dataset { .. } | Command::Compare { .. } | Command::FitSensor { .. } => {
            anyhow::bail!("this command runs locally, without a server")
        }
    }
    if let Some(server) = local {
        server.shutdown().await?;
    }
    Ok(())
}
