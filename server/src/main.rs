use clap::Parser;
use facestream_server::config::{Cli, Command, LogConfig, LogFormat};

fn init_tracing(log: &LogConfig) {
    let filter = tracing_subscriber::EnvFilter::try_new(&log.log).unwrap_or_else(|e| {
        eprintln!("bad --log filter {:?} ({e}); using \"info\"", log.log);
        tracing_subscriber::EnvFilter::new("info")
    });
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr);
    match log.log_format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().init(),
    }
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! { _ = ctrl_c => {}, _ = term => {} }
}

#[tokio::main]
async fn main() -> anyhow::Result<()> {
    let started = std::time::Instant::now();
    let cli = Cli::parse();
    let config = match cli.command {
        Some(Command::Animate(args)) => {
            init_tracing(&LogConfig {
                log_format: LogFormat::Text,
                log: "warn".into(),
            });
            return facestream_server::animate::run(args).await;
        }
        Some(Command::Serve(config)) => config,
        None => cli.serve,
    };
    init_tracing(&config.log);
    let server = facestream_server::Server::build(&config)?;
    let (grpc, http) = facestream_server::bind(&config).await?;
    tracing::info!(ms = started.elapsed().as_millis() as u64, "ready");
    server.run(grpc, http, shutdown_signal()).await
}
