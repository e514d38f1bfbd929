//! `keel foxglove`: the channels `keel record` writes (see `channels`), served live over the
//! Foxglove WebSocket protocol on localhost by the `foxglove` crate's server, for watching a
//! robot or a `keel sim` from Foxglove. Like the recorder it reads the published rings and
//! boards from its own process.

use crate::attach::{self, Attached, parse_duration};
use crate::channels::{self, Collector, Sink};
use anyhow::Context;
use serde_json::Value;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::{Duration, Instant};

/// `keel foxglove` options.
#[derive(Debug, Clone, clap::Args)]
#[command(
    after_help = "Examples:\n  keel foxglove                         # ws://127.0.0.1:8765, the instance `default` or the only one\n  keel foxglove --instance sim4242 --port 0 --json   # any free port, printed as JSON\nThen open Foxglove and connect to the WebSocket URL it prints."
)]
pub struct FoxgloveArgs {
    /// Instance to serve (default: `default`, or the only one running).
    #[arg(long)]
    pub instance: Option<String>,
    /// Address to listen on (keep it on loopback unless you mean to expose the robot).
    #[arg(long, default_value = "127.0.0.1")]
    pub host: String,
    /// Port (0: any free port; the one taken is printed).
    #[arg(long, default_value_t = 8765)]
    pub port: u16,
    /// Robot config (joint names, SocketCAN interfaces); the reference robot when absent.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Stop after this long (default: until Ctrl-C or the instance stops).
    #[arg(short = 'D', long, value_parser = parse_duration)]
    pub duration: Option<Duration>,
    /// Print the listening address as one JSON line (and the message counts at the end).
    #[arg(long)]
    pub json: bool,
}

/// Foxglove channels as a [`Sink`].
struct FoxgloveSink {
    channels: Vec<Arc<foxglove::RawChannel>>,
}

impl Sink for FoxgloveSink {
    fn add_channel(
        &mut self,
        topic: &str,
        schema_name: &str,
        schema: &Value,
    ) -> anyhow::Result<u16> {
        let ch = foxglove::ChannelBuilder::new(topic)
            .message_encoding("json")
            .schema(foxglove::Schema::new(
                schema_name,
                "jsonschema",
                serde_json::to_vec(schema)?,
            ))
            .build_raw()
            .map_err(|e| anyhow::anyhow!("foxglove channel {topic}: {e}"))?;
        self.channels.push(ch);
        Ok((self.channels.len() - 1) as u16)
    }

    fn write(&mut self, channel: u16, log_time_ns: u64, msg: &[u8]) -> anyhow::Result<()> {
        self.channels[usize::from(channel)].log_with_meta(
            msg,
            foxglove::PartialMetadata {
                log_time: Some(log_time_ns),
            },
        );
        Ok(())
    }
}

/// Runs `keel foxglove`.
pub fn run(a: &FoxgloveArgs) -> anyhow::Result<()> {
    keel_daemon::install_termination_handler();
    let instance = attach::resolve_instance(a.instance.as_deref())?;
    attach::wait_live(&instance, Duration::from_secs(10))?;
    let (text, origin) = crate::sim::robot_config_text(a.config.as_deref())?;
    let robot = keel_robot::RobotConfig::from_toml(&text, &origin)?;
    let att = Attached::open(&instance, false, None)?;
    let mut c = Collector::new(
        att,
        FoxgloveSink {
            channels: Vec::new(),
        },
        channels::joint_names(&robot),
        &channels::socketcan_buses(&robot),
    )
    .context("attaching")?;
    // Every channel exists before a client can connect (see `Writer::declare_channels`).
    c.declare_channels()?;
    let server = foxglove::WebSocketServer::new()
        .name(format!("keel {instance}"))
        .bind(a.host.clone(), a.port)
        .start_blocking()
        .map_err(|e| anyhow::anyhow!("starting the Foxglove WebSocket server: {e}"))?;
    let port = server.port();
    let url = format!("ws://{}:{port}", a.host);
    if a.json {
        println!(
            "{}",
            serde_json::json!({"instance": instance, "host": a.host, "port": port, "url": url})
        );
    } else {
        eprintln!("keel foxglove: instance {instance} on {url} (Ctrl-C stops)");
    }
    let t0 = Instant::now();
    let mut last_data = Instant::now();
    loop {
        let n = c.poll()?;
        if n > 0 {
            last_data = Instant::now();
        } else {
            std::thread::sleep(Duration::from_millis(1));
        }
        if keel_daemon::terminate_requested() || a.duration.is_some_and(|d| t0.elapsed() >= d) {
            break;
        }
        if last_data.elapsed() > Duration::from_secs(3) {
            eprintln!("keel foxglove: instance {instance} stopped publishing");
            break;
        }
    }
    let counts = c.writer.counts.clone();
    drop(c);
    let _ = server.stop();
    if a.json {
        println!("{}", serde_json::json!({ "topics": counts }));
    }
    Ok(())
}
