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
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn")),
        )
        .init();
    let cli = Cli::parse();
    let local = match &cli.server {
        Some(_) => None,
        None => Some(
            InProcessServer::start_default()
                .await
                .context("starting the in-process server")?,
        ),
    };
    let url = cli
        .server
        .clone()
        .or_else(|| local.as_ref().map(InProcessServer::url))
        .unwrap_or_default();
    let mut client = PhytacClient::connect(url.clone())
        .await
        .with_context(|| format!("connecting to {url}"))?
        .max_decoding_message_size(256 << 20)
        .max_encoding_message_size(256 << 20);
    match cli.command {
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
    }
    if let Some(server) = local {
        server.shutdown().await?;
    }
    Ok(())
}
