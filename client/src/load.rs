//! `phytac-client load`: many clients at once against one server, as a
//! robot cell or a load test would be. N servo sessions stream frames at a
//! fixed rate (each frame waits for its answer, as a controller's loop
//! does), M goal clients and K rank clients call back to back, for a set
//! duration; then per RPC: throughput, latency percentiles, missed
//! periods, errors by code, and the server's threads and memory when it
//! runs on this machine.
//!
//! Frames are replayed, pre-encoded once, so that the client's own cost
//! per frame is a copy: the real sample's difference frames
//! (`--frames real`), or a synthetic imprint that grows frame by frame
//! (`--frames synthetic`), at their native size or any other, as raw RGB8,
//! PNG or JPEG.

use std::collections::BTreeMap;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context as _;
use phytac_image::RgbImage;
use phytac_proto::v1::{self as pb, phytac_client::PhytacClient, servo_request::Msg};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::transport::Channel;

/// How frames travel.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Encoding {
    /// `RawImage`, RGB8.
    Raw,
    /// PNG, RGB8.
    Png,
    /// Baseline JPEG, quality 90.
    Jpeg,
}

/// Where frames come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum FrameSource {
    /// The real sample's trial Tool/Screw1/1, left pad (400 × 700), in
    /// order: first contact to the stable grasp.
    Real,
    /// A grey frame with an imprint that grows each frame (400 × 700).
    Synthetic,
}

/// A load run's settings.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoadConfig {
    /// Servo sessions streaming at once.
    pub servo_sessions: usize,
    /// Frames per second per session.
    pub rate_hz: f64,
    /// Frame encoding.
    pub encoding: Encoding,
    /// Frame size sent, `None`: the source's own.
    pub size: Option<(u32, u32)>,
    /// Frame source.
    pub frames: FrameSource,
    /// Goal clients calling back to back.
    pub goal_clients: usize,
    /// Draws per goal (`None`: the server's default).
    pub goal_samples: Option<u32>,
    /// Rank clients calling back to back.
    pub rank_clients: usize,
    /// How long to load, after the warm-up.
    pub duration: Duration,
    /// Calls before this are not counted.
    pub warmup: Duration,
    /// The server's process, for its threads and memory (`None`: not
    /// sampled).
    pub server_pid: Option<u32>,
}

/// One RPC's tally.
#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct RpcReport {
    /// Calls (or frames) answered OK.
    pub ok: u64,
    /// Answered per second, OK only.
    pub ok_per_s: f64,
    /// Latency percentiles of OK answers, ms.
    pub p50_ms: f64,
    /// 99th percentile, ms.
    pub p99_ms: f64,
    /// Slowest, ms.
    pub max_ms: f64,
    /// Frames whose answer took longer than the period (servo only).
    pub missed_periods: u64,
    /// Errors by gRPC code name; servo frames answered SKIPPED (over
    /// capacity, refused within their budget) count as
    /// `ResourceExhausted`.
    pub errors: BTreeMap<String, u64>,
    /// The slowest SKIPPED answer, ms (servo only).
    pub refused_max_ms: f64,
}

/// The server process's threads and resident memory.
#[derive(Debug, Clone, Copy, Default, serde::Serialize)]
pub struct ProcessSample {
    /// Threads.
    pub threads: u64,
    /// Resident set, MB.
    pub rss_mb: f64,
}

/// What a run measured.
#[derive(Debug, Clone, serde::Serialize)]
pub struct LoadReport {
    /// The settings.
    pub config: LoadConfig,
    /// Bytes of one frame on the wire (the first frame).
    pub frame_bytes: usize,
    /// Frame size sent.
    pub frame_size: (u32, u32),
    /// Seconds counted.
    pub measured_s: f64,
    /// Per RPC: `ServoStep` (per frame), `PredictTactileGoal`,
    /// `RankGrasps`.
    pub rpcs: BTreeMap<String, RpcReport>,
    /// The server before, at its peak during, and after the load.
    pub server_before: Option<ProcessSample>,
    /// Peak threads and RSS during the load.
    pub server_peak: Option<ProcessSample>,
    /// After the load ended.
    pub server_after: Option<ProcessSample>,
    /// What the server says each kind of frame costs it (GetModelInfo's
    /// `frame_costs`: encoding, width, height, µs), cheapest first.
    pub server_frame_costs: Vec<(String, u32, u32, f64)>,
}

/// Latencies and errors one task collected.
#[derive(Debug, Default)]
struct Tally {
    latencies_ms: Vec<f64>,
    missed: u64,
    errors: BTreeMap<String, u64>,
    /// Slowest refusal (a SKIPPED frame), ms.
    refused_max_ms: f64,
}

impl Tally {
    fn error(&mut self, status: &tonic::Status) {
        *self
            .errors
            .entry(format!("{:?}", status.code()))
            .or_default() += 1;
    }

    fn merge(&mut self, other: Tally) {
        self.latencies_ms.extend(other.latencies_ms);
        self.missed += other.missed;
        self.refused_max_ms = self.refused_max_ms.max(other.refused_max_ms);
        for (k, v) in other.errors {
            *self.errors.entry(k).or_default() += v;
        }
    }

    fn report(mut self, seconds: f64) -> RpcReport {
        self.latencies_ms.sort_by(f64::total_cmp);
        let q = |p: f64| {
            if self.latencies_ms.is_empty() {
                return 0.0;
            }
            let i = ((p * self.latencies_ms.len() as f64).ceil() as usize)
                .clamp(1, self.latencies_ms.len());
            self.latencies_ms[i - 1]
        };
        RpcReport {
            ok: self.latencies_ms.len() as u64,
            ok_per_s: self.latencies_ms.len() as f64 / seconds.max(1e-9),
            p50_ms: q(0.5),
            p99_ms: q(0.99),
            max_ms: self.latencies_ms.last().copied().unwrap_or(0.0),
            missed_periods: self.missed,
            errors: self.errors,
            refused_max_ms: self.refused_max_ms,
        }
    }
}

/// Reads `/proc/<pid>/status`.
pub fn sample_process(pid: u32) -> Option<ProcessSample> {
    let text = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    let field = |name: &str| {
        text.lines()
            .find_map(|l| l.strip_prefix(name))
            .and_then(|v| v.split_whitespace().next()?.parse::<u64>().ok())
    };
    Some(ProcessSample {
        threads: field("Threads:")?,
        rss_mb: field("VmRSS:")? as f64 / 1024.0,
    })
}

fn encode(img: &RgbImage, encoding: Encoding) -> anyhow::Result<pb::Image> {
    let data = match encoding {
        Encoding::Raw => pb::image::Data::Raw(pb::RawImage {
            width: img.width,
            height: img.height,
            channels: 3,
            data: img.data.clone(),
        }),
        Encoding::Png => pb::image::Data::Encoded(img.to_png()?),
        Encoding::Jpeg => {
            let mut out = Vec::new();
            let (w, h) = (u16::try_from(img.width)?, u16::try_from(img.height)?);
            jpeg_encoder::Encoder::new(&mut out, 90).encode(
                &img.data,
                w,
                h,
                jpeg_encoder::ColorType::Rgb,
            )?;
            pb::image::Data::Encoded(out)
        }
    };
    Ok(pb::Image { data: Some(data) })
}

/// The real sample's trial frames, in order, and the trial folder.
fn real_frames() -> anyhow::Result<(Vec<RgbImage>, PathBuf)> {
    let root = std::env::current_dir()?;
    let sample = phytac_dataset::sample_dir(&root).ok_or_else(|| {
        anyhow::anyhow!(
            "--frames real needs the real sample ({} or ../shared/data/phy-tac-sample); use --frames synthetic without it",
            phytac_dataset::SAMPLE_ENV
        )
    })?;
    let pad = sample.join("Tool/Screw1/1/L");
    let dir = pad.join("difference");
    let mut numbered: Vec<(u32, PathBuf)> = std::fs::read_dir(&dir)
        .with_context(|| format!("reading {}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter_map(|p| Some((p.file_stem()?.to_str()?.parse().ok()?, p)))
        .collect();
    numbered.sort();
    let frames = numbered
        .iter()
        .map(|(_, p)| {
            let bytes = std::fs::read(p)?;
            Ok(RgbImage::from_png(&bytes, 1 << 24)?)
        })
        .collect::<anyhow::Result<Vec<_>>>()?;
    anyhow::ensure!(!frames.is_empty(), "no frames in {}", dir.display());
    Ok((frames, pad))
}

/// A 400 × 700 grey frame with an imprint of `radius` px.
fn synthetic_frame(radius: f64) -> RgbImage {
    let (w, h) = (400usize, 700usize);
    let mut d = vec![110u8; w * h * 3];
    for y in 0..h {
        for x in 0..w {
            let r2 = (x as f64 - 200.0).powi(2) + (y as f64 - 350.0).powi(2);
            if r2 < radius * radius {
                d[(y * w + x) * 3] = 170;
                d[(y * w + x) * 3 + 2] = 70;
            }
        }
    }
    RgbImage {
        width: w as u32,
        height: h as u32,
        data: d,
    }
}

/// Pre-encoded frames of a run, and what goal and rank clients send.
struct Workload {
    frames: Vec<pb::Image>,
    goal: pb::Image,
    goal_request: pb::PredictTactileGoalRequest,
    rank_request: pb::RankGraspsRequest,
    frame_bytes: usize,
    frame_size: (u32, u32),
}

fn workload(cfg: &LoadConfig) -> anyhow::Result<Workload> {
    let (mut images, depth) = match cfg.frames {
        FrameSource::Real => {
            let (frames, pad) = real_frames()?;
            let depth =
                RgbImage::from_png(&std::fs::read(pad.join("contact_depth.png"))?, 1 << 24)?;
            (frames, depth)
        }
        FrameSource::Synthetic => {
            let frames: Vec<RgbImage> = (0..60)
                .map(|i| synthetic_frame(20.0 + 2.0 * i as f64))
                .collect();
            (frames, synthetic_frame(100.0))
        }
    };
    if let Some((w, h)) = cfg.size {
        images = images
            .iter()
            .map(|f| f.resize(w, h))
            .collect::<Result<_, _>>()?;
    }
    let frame_size = (images[0].width, images[0].height);
    let frames = images
        .iter()
        .map(|f| encode(f, cfg.encoding))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let frame_bytes = match &frames[0].data {
        Some(pb::image::Data::Raw(r)) => r.data.len(),
        Some(pb::image::Data::Encoded(b)) => b.len(),
        None => 0,
    };
    let goal = frames[frames.len() - 1].clone();
    let goal_request = pb::PredictTactileGoalRequest {
        first_contact: Some(encode(&images[0], Encoding::Png)?),
        contact_depth: Some(encode(&depth, Encoding::Png)?),
        mass_g: 16.7,
        texture: "PLA".into(),
        samples: cfg.goal_samples,
        ..Default::default()
    };
    let rank_request = crate::rank::mesh_request(
        &crate::mesh::Mesh::cuboid(20.0, 15.0, 30.0),
        pb::SamplerOptions::default(),
        None,
    );
    Ok(Workload {
        frames,
        goal,
        goal_request,
        rank_request,
        frame_bytes,
        frame_size,
    })
}

/// One servo session: frames at the rate, each after the last's answer,
/// the session reopened after any error; until `end`.
async fn servo_session(
    client: PhytacClient<Channel>,
    work: Arc<Workload>,
    period: Duration,
    offset: Duration,
    counted_from: Instant,
    end: Instant,
) -> Tally {
    let mut tally = Tally::default();
    tokio::time::sleep(offset).await;
    let mut frame_index = 0usize;
    while Instant::now() < end {
        let mut client = client.clone();
        let (tx, rx) = mpsc::channel(2);
        let start = pb::ServoStart {
            goal: Some(work.goal.clone()),
            ..Default::default()
        };
        if tx
            .send(pb::ServoRequest {
                msg: Some(Msg::Start(start)),
            })
            .await
            .is_err()
        {
            break;
        }
        let mut answers = match client.servo_step(ReceiverStream::new(rx)).await {
            Ok(r) => r.into_inner(),
            Err(s) => {
                tally.error(&s);
                tokio::time::sleep(period).await;
                continue;
            }
        };
        let mut ticker = tokio::time::interval(period);
        ticker.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Skip);
        let mut step = 0u64;
        loop {
            ticker.tick().await;
            if Instant::now() >= end {
                return tally;
            }
            step += 1;
            let image = work.frames[frame_index % work.frames.len()].clone();
            frame_index += 1;
            let sent = Instant::now();
            let frame = pb::TactileFrame {
                step,
                image: Some(image),
                feedback_mm: 40.0,
                ..Default::default()
            };
            if tx
                .send(pb::ServoRequest {
                    msg: Some(Msg::Frame(frame)),
                })
                .await
                .is_err()
            {
                break;
            }
            let answer = answers.message().await;
            let took = sent.elapsed();
            let counted = sent >= counted_from;
            match answer {
                Ok(Some(cmd)) if cmd.mode == pb::ServoMode::Skipped as i32 => {
                    if counted {
                        *tally.errors.entry("ResourceExhausted".into()).or_default() += 1;
                        tally.refused_max_ms = tally.refused_max_ms.max(took.as_secs_f64() * 1e3);
                    }
                }
                Ok(Some(_)) => {
                    if counted {
                        tally.latencies_ms.push(took.as_secs_f64() * 1e3);
                        if took > period {
                            tally.missed += 1;
                        }
                    }
                }
                Ok(None) => break,
                Err(s) => {
                    if counted {
                        tally.error(&s);
                    }
                    break;
                }
            }
        }
    }
    tally
}

/// One client calling `call` back to back until `end`.
async fn back_to_back<F, Fut, T>(mut call: F, counted_from: Instant, end: Instant) -> Tally
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = Result<T, tonic::Status>>,
{
    let mut tally = Tally::default();
    while Instant::now() < end {
        let sent = Instant::now();
        let result = call().await;
        if sent < counted_from {
            continue;
        }
        match result {
            Ok(_) => tally.latencies_ms.push(sent.elapsed().as_secs_f64() * 1e3),
            Err(s) => {
                tally.error(&s);
                if s.code() == tonic::Code::ResourceExhausted
                    || s.code() == tonic::Code::Unavailable
                {
                    tokio::time::sleep(Duration::from_millis(50)).await;
                }
            }
        }
    }
    tally
}

/// Runs the load against `channel`. Each servo session and client is a
/// task on this runtime; frames are encoded before the clock starts.
pub async fn run(channels: Vec<Channel>, cfg: LoadConfig) -> anyhow::Result<LoadReport> {
    anyhow::ensure!(!channels.is_empty(), "no connection to load");
    let settings = cfg.clone();
    let work = Arc::new(tokio::task::spawn_blocking(move || workload(&settings)).await??);
    let clients: Vec<PhytacClient<Channel>> = channels
        .into_iter()
        .map(|c| {
            PhytacClient::new(c)
                .max_decoding_message_size(256 << 20)
                .max_encoding_message_size(256 << 20)
        })
        .collect();
    let mut next = 0usize;
    let mut client = move || {
        next += 1;
        clients[next % clients.len()].clone()
    };
    let server_frame_costs = match client().get_model_info(pb::GetModelInfoRequest {}).await {
        Ok(info) => info
            .into_inner()
            .frame_costs
            .into_iter()
            .map(|c| (c.encoding, c.width, c.height, c.micros))
            .collect(),
        Err(_) => Vec::new(),
    };
    let before = cfg.server_pid.and_then(sample_process);
    let start = Instant::now();
    let counted_from = start + cfg.warmup;
    let end = counted_from + cfg.duration;
    let period = Duration::from_secs_f64(1.0 / cfg.rate_hz.max(0.1));

    let mut servo = Vec::new();
    for i in 0..cfg.servo_sessions {
        // Sessions spread over one period, as unsynchronised robots are.
        let offset = period.mul_f64(i as f64 / cfg.servo_sessions.max(1) as f64);
        servo.push(tokio::spawn(servo_session(
            client(),
            work.clone(),
            period,
            offset,
            counted_from,
            end,
        )));
    }
    let mut goals = Vec::new();
    for i in 0..cfg.goal_clients {
        let c = client();
        let work = work.clone();
        goals.push(tokio::spawn(async move {
            let mut seed = i as u64;
            back_to_back(
                move || {
                    let mut c = c.clone();
                    let mut req = work.goal_request.clone();
                    seed += 1000;
                    req.seed = seed;
                    async move { c.predict_tactile_goal(req).await }
                },
                counted_from,
                end,
            )
            .await
        }));
    }
    let mut ranks = Vec::new();
    for _ in 0..cfg.rank_clients {
        let c = client();
        let work = work.clone();
        ranks.push(tokio::spawn(back_to_back(
            move || {
                let mut c = c.clone();
                let req = work.rank_request.clone();
                async move { c.rank_grasps(req).await }
            },
            counted_from,
            end,
        )));
    }
    let mut peak = before;
    if let Some(pid) = cfg.server_pid {
        while Instant::now() < end {
            tokio::time::sleep(Duration::from_millis(200)).await;
            if let (Some(s), Some(p)) = (sample_process(pid), peak.as_mut()) {
                p.threads = p.threads.max(s.threads);
                p.rss_mb = p.rss_mb.max(s.rss_mb);
            }
        }
    }
    let mut rpcs = BTreeMap::new();
    let measured_s = cfg.duration.as_secs_f64();
    for (name, tasks) in [
        ("ServoStep", servo),
        ("PredictTactileGoal", goals),
        ("RankGrasps", ranks),
    ] {
        if tasks.is_empty() {
            continue;
        }
        let mut all = Tally::default();
        for t in tasks {
            all.merge(t.await?);
        }
        rpcs.insert(name.to_string(), all.report(measured_s));
    }
    // Let the server settle before the after-sample: streams closed,
    // buffers freed, and a second of quiet, after which it returns its
    // free memory to the OS.
    tokio::time::sleep(Duration::from_secs(3)).await;
    let after = cfg.server_pid.and_then(sample_process);
    Ok(LoadReport {
        frame_bytes: work.frame_bytes,
        frame_size: work.frame_size,
        config: cfg,
        measured_s,
        rpcs,
        server_before: before,
        server_peak: peak,
        server_after: after,
        server_frame_costs,
    })
}

/// The report as a table.
pub fn format_report(r: &LoadReport) -> String {
    let mut out = format!(
        "{} servo sessions at {} Hz ({:?}, {}×{}, {} bytes a frame, {:?} frames), {} goal and {} rank clients, {:.0} s counted\n",
        r.config.servo_sessions,
        r.config.rate_hz,
        r.config.encoding,
        r.frame_size.0,
        r.frame_size.1,
        r.frame_bytes,
        r.config.frames,
        r.config.goal_clients,
        r.config.rank_clients,
        r.measured_s
    );
    out += &format!(
        "{:<20} {:>8} {:>9} {:>8} {:>8} {:>8} {:>7}  errors\n",
        "rpc", "ok", "ok/s", "p50 ms", "p99 ms", "max ms", "missed"
    );
    for (name, x) in &r.rpcs {
        let errors = if x.errors.is_empty() {
            "-".to_string()
        } else {
            x.errors
                .iter()
                .map(|(k, v)| format!("{k} {v}"))
                .collect::<Vec<_>>()
                .join(", ")
        };
        let refused = if x.refused_max_ms > 0.0 {
            format!(
                " (skipped frames answered within {:.2} ms)",
                x.refused_max_ms
            )
        } else {
            String::new()
        };
        out += &format!(
            "{:<20} {:>8} {:>9.1} {:>8.2} {:>8.2} {:>8.2} {:>7}  {}{}\n",
            name, x.ok, x.ok_per_s, x.p50_ms, x.p99_ms, x.max_ms, x.missed_periods, errors, refused
        );
    }
    if !r.server_frame_costs.is_empty() {
        let costs: Vec<String> = r
            .server_frame_costs
            .iter()
            .map(|(e, w, h, us)| format!("{e} {w}×{h} {us:.1} µs"))
            .collect();
        out += &format!("server's frame costs: {}\n", costs.join(", "));
    }
    if let (Some(b), Some(p), Some(a)) = (r.server_before, r.server_peak, r.server_after) {
        out += &format!(
            "server: threads {} → peak {} → {}; RSS {:.0} → peak {:.0} → {:.0} MB\n",
            b.threads, p.threads, a.threads, b.rss_mb, p.rss_mb, a.rss_mb
        );
    }
    out
}
