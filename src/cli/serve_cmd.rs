//! `volpaint serve-model`: publish the newest model over HTTP for renderers
//! started with `--follow URL` (see [`crate::remote`]).

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::path::PathBuf;

use anyhow::Result;
use clap::Args;

use crate::remote::{ModelServer, DEFAULT_PORT, WATCH_INTERVAL};

#[derive(Debug, Args)]
pub struct ServeArgs {
    /// Model file to publish; rewrites (e.g. by `train --out`) are picked up.
    #[arg(long)]
    pub model: PathBuf,
    /// TCP port (0 picks a free one and prints it).
    #[arg(long, default_value_t = DEFAULT_PORT)]
    pub port: u16,
    /// Address to listen on. Anything but loopback makes the weights
    /// readable from other machines (plain HTTP, no authentication).
    #[arg(long, default_value_t = IpAddr::V4(Ipv4Addr::LOCALHOST))]
    pub bind: IpAddr,
}

pub fn run(args: ServeArgs) -> Result<()> {
    let addr = SocketAddr::new(args.bind, args.port);
    // ModelServer::bind warns (tracing) when `addr` is not loopback.
    let mut server = ModelServer::bind(&args.model, addr)?;
    println!(
        "serving {} at {} ({}-byte weights body, generation {}); Ctrl-C stops",
        args.model.display(),
        server.url(),
        server.body_len(),
        server.generation()
    );
    // Runs until the process is interrupted.
    let mut shown = server.generation();
    loop {
        server.serve_once(WATCH_INTERVAL);
        if server.generation() != shown {
            shown = server.generation();
            println!(
                "now serving generation {shown} ({}-byte weights body)",
                server.body_len()
            );
        }
    }
}
