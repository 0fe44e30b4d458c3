//! `hil-daemon probe`: what is on the bus, by reads only.
//!
//! Its reference is `docs/commands/probe.md`; its flags' doc comments are its `--help`.

use anyhow::Context;

// The flags of `hil-daemon probe` (the command's about is its variant's doc comment).
#[derive(clap::Args, Debug)]
#[command(after_long_help = "Reference: docs/commands/probe.md")]
pub struct Args {
    /// SocketCAN interface (can0, vcan0).
    #[arg(long, value_name = "IFACE")]
    pub iface: String,
    /// The drive to probe.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u8).range(1..=127), conflicts_with = "scan", required_unless_present = "scan")]
    pub node_id: Option<u8>,
    /// Find the nodes on the bus instead.
    #[arg(long)]
    pub scan: bool,
    /// How long to listen for heartbeats \[ms\].
    #[arg(long, value_name = "MS", default_value = "1500")]
    pub listen_ms: u64,
    /// Each SDO answer is awaited this long \[ms\] (with --scan, all answers together).
    #[arg(long, value_name = "MS", default_value = "500")]
    pub sdo_timeout_ms: u64,
    /// Print JSON instead of the report.
    #[arg(long)]
    pub json: bool,
}

/// Runs `hil-daemon probe`; the process's exit code.
pub fn run(args: Args) -> anyhow::Result<u8> {
    let Args {
        iface,
        node_id,
        scan,
        listen_ms,
        sdo_timeout_ms,
        json,
    } = args;
    let bus = can_protocol::bus::SocketCanBus::open(&iface)?;
    let rt = tokio::runtime::Builder::new_current_thread()
        .enable_all()
        .build()
        .context("tokio runtime")?;
    let listen = std::time::Duration::from_millis(listen_ms);
    let timeout = std::time::Duration::from_millis(sdo_timeout_ms);
    rt.block_on(async {
        let mut bus = can_protocol::bus::AsyncBus::new(Box::new(bus))?;
        match (node_id, scan) {
            (Some(n), _) => {
                let node =
                    can_protocol::NodeId::new(n).map_err(|_| anyhow::anyhow!("node id {n}"))?;
                let r = hil_daemon::probe::probe(&mut bus, node, listen, timeout).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&r)?);
                } else {
                    print!("{}", hil_daemon::probe::render(&r));
                }
                Ok(if r.device_type.is_some() { 0 } else { 1 })
            }
            (None, _) => {
                let nodes = hil_daemon::probe::scan(&mut bus, listen, timeout).await?;
                if json {
                    println!("{}", serde_json::to_string_pretty(&nodes)?);
                } else {
                    if nodes.is_empty() {
                        println!("no node answered on {iface}");
                    }
                    for n in &nodes {
                        println!(
                            "node {:3}: {}, device type {}",
                            n.node,
                            n.nmt_state.map_or_else(
                                || "no heartbeat".to_owned(),
                                |s| format!("heartbeat {s:?}")
                            ),
                            n.device_type.map_or_else(
                                || "no SDO answer".to_owned(),
                                |t| format!("0x{t:08X}")
                            )
                        );
                    }
                }
                Ok(if nodes.is_empty() { 1 } else { 0 })
            }
        }
    })
}
