//! `phytac-server`: parses the configuration and runs the service.

mod cli;

use anyhow::Context;
use clap::Parser;
use tracing_subscriber::EnvFilter;

fn main() -> anyhow::Result<()> {
    // Before the runtime starts its threads: this writes the environment.
    phytac_models::compute::init_process()?;
    let args = cli::Args::parse();
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        // A fixed pool: under overload, blocking work queues instead of
        // adding threads (tokio's default grows to 512).
        .max_blocking_threads(args.blocking_threads.max(1))
        // ... whose threads, once started, stay (the default lets idle
        // ones exit after 10 s, to be started again under the next load).
        .thread_keep_alive(std::time::Duration::from_secs(365 * 24 * 3600))
        .build()
        .context("cannot start the async runtime")?
        .block_on(run(args))
}

async fn run(args: cli::Args) -> anyhow::Result<()> {
    if let Some(cli::Command::Health(h)) = &args.command {
        let probe = h.probe(args.listen)?;
        return match phytac_server::probe::check(&probe).await {
            Ok(tonic_health::pb::health_check_response::ServingStatus::Serving) => {
                println!("{}: SERVING", probe.addr);
                Ok(())
            }
            Ok(other) => anyhow::bail!("{}: {other:?}", probe.addr),
            Err(e) => anyhow::bail!("{e}"),
        };
    }
    let config = args.config()?;
    start_blocking_threads(config.blocking_threads.max(1)).await;
    let filter = EnvFilter::try_from_default_env().or_else(|_| EnvFilter::try_new(&args.log))?;
    match args.log_format {
        cli::LogFormat::Text => {
            // Colour only on a terminal: log collectors in containers get
            // plain text.
            let ansi = std::io::IsTerminal::is_terminal(&std::io::stdout());
            tracing_subscriber::fmt()
                .with_env_filter(filter)
                .with_ansi(ansi)
                .init();
        }
        cli::LogFormat::Json => tracing_subscriber::fmt()
            .json()
            .flatten_event(true)
            .with_current_span(false)
            .with_env_filter(filter)
            .init(),
    }
    let listener = phytac_server::bind(&config)
        .await
        .with_context(|| format!("cannot listen on {}", config.listen))?;
    tracing::info!(
        addr = %listener.local_addr()?,
        max_message_bytes = config.max_message_bytes,
        max_concurrent_calls = config.max_concurrent_calls,
        tls = config.tls.is_some(),
        mutual_tls = config.tls.as_ref().is_some_and(|t| t.client_ca.is_some()),
        bearer_token = config.auth_token.is_some(),
        "phytac-server listening"
    );
    phytac_server::serve(&config, listener, phytac_server::termination_signal()).await?;
    tracing::info!("phytac-server stopped");
    Ok(())
}

/// Starts every thread of the blocking pool now (each of `n` tasks waits
/// for all the others, so each needs a thread of its own), and with the
/// runtime's keep-alive they stay: the server's thread count is fixed from
/// its start, not only bounded. Costs `n` idle threads.
async fn start_blocking_threads(n: usize) {
    let met = std::sync::Arc::new(std::sync::Barrier::new(n));
    let tasks: Vec<_> = (0..n)
        .map(|_| {
            let met = met.clone();
            tokio::task::spawn_blocking(move || {
                met.wait();
            })
        })
        .collect();
    for task in tasks {
        let _ = task.await;
    }
}
