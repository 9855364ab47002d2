//! The Zenoh row of `hil bench transport`: the round trip a controller on another host sees,
//! on loopback. The measuring process stands in for the plant on an instance of its own;
//! `hil-zenoh plant` joins it, carries each Sample over Zenoh (TCP on 127.0.0.1, multicast
//! scouting off) to `hil-zenoh controller`, which publishes it on a second instance where
//! the usual `hil bench peer` (the `hil-block` row's) answers; the Command goes back the
//! same way. So the row is shared memory, bridge, Zenoh, bridge, shared memory, both ways:
//! the path of `hil run` with a `[remote]` controller. Zenoh stays out of `hil`: both
//! bridges are the `hil-zenoh` program next to this one; without it the row is left out
//! with a note naming the build command.

use std::path::Path;
use std::process::{Child, Stdio};
use std::time::Duration;

use anyhow::{bail, Context};
use runtime::clock::monotonic_ns;
use runtime::wait::WaitStrategy;

use crate::harness::endpoint::HilParent;
use crate::harness::round_trip::{ping_pong, Measured};
use crate::transport::{spawn_peer, Transport};

/// The Zenoh bridge program, or why the row is left out.
pub(crate) fn bridge_program() -> Result<std::path::PathBuf, runtime::process::SiblingMissing> {
    runtime::process::own_sibling_executable("hil-zenoh", "hil-zenoh")
}

/// A bridge process, stopped and reaped when dropped.
struct Bridge(Child);

impl Bridge {
    fn start(program: &Path, args: &[String]) -> anyhow::Result<Self> {
        let mut command = std::process::Command::new(program);
        command
            .args(args)
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(Stdio::inherit());
        runtime::process::die_with_parent(&mut command);
        let child = command
            .spawn()
            .with_context(|| format!("cannot start {}", program.display()))?;
        Ok(Self(child))
    }

    /// Waits up to `limit` for the bridge to leave by itself (it does after the end-of-run
    /// sample).
    fn finish(mut self, limit: Duration) -> anyhow::Result<()> {
        let give_up = monotonic_ns() + limit.as_nanos() as u64;
        while monotonic_ns() < give_up {
            if let Some(status) = self.0.try_wait()? {
                if !status.success() {
                    bail!("hil-zenoh failed ({status})");
                }
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        bail!(
            "hil-zenoh did not leave within {} s after the end of the run",
            limit.as_secs()
        )
    }
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if matches!(self.0.try_wait(), Ok(None)) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
}

/// A TCP port that was free a moment ago on 127.0.0.1.
fn free_port() -> anyhow::Result<u16> {
    let listener = std::net::TcpListener::bind("127.0.0.1:0").context("cannot find a free port")?;
    Ok(listener.local_addr()?.port())
}

/// Measures the Zenoh row: `warmup + iterations` round trips through both bridges.
pub(crate) fn measure(
    program: &Path,
    warmup: u64,
    iterations: u64,
    peer_cpu: Option<usize>,
) -> anyhow::Result<Measured> {
    let instance = runtime::names::unique_instance("bench-z");
    let local = format!("{instance}-far");
    let port = free_port()?;
    let endpoint_text = format!("tcp/127.0.0.1:{port}");
    let dir = std::env::temp_dir().join(format!("gantry-hil-{instance}"));
    std::fs::create_dir_all(&dir).with_context(|| format!("cannot create {}", dir.display()))?;
    let result = (|| {
        // What the plant side reads: controller 1 is remote, the link is loopback only.
        let mut scenario = runtime::scenario::Scenario::default_scenario();
        let mut remote = runtime::scenario::RemoteConfig::new(vec![1]);
        remote.listen = vec![endpoint_text.clone()];
        scenario.remote = Some(remote);
        scenario.run.startup_timeout_s = 10.0;
        let scenario_path = dir.join("scenario.toml");
        std::fs::write(&scenario_path, scenario.to_toml())?;

        let mut endpoint = HilParent::open(&instance, WaitStrategy::Block, 1)?;
        let plant_side = Bridge::start(
            program,
            &[
                "plant".to_string(),
                format!("--scenario={}", scenario_path.display()),
                format!("--instance={instance}"),
            ],
        )?;
        let controller_side = Bridge::start(
            program,
            &[
                "controller".to_string(),
                format!("--instance={instance}"),
                format!("--local-instance={local}"),
                format!("--connect={endpoint_text}"),
                "--attach".to_string(),
            ],
        )?;
        let mut peer = spawn_peer(Transport::HilBlock, &local, warmup, peer_cpu)?;
        peer.expect_line("ready")?;
        // The chain is up when the plant side writes the command board on our instance (a
        // Sample posted before its sample reader is there would never be taken).
        let give_up = monotonic_ns() + 15_000_000_000;
        while endpoint.command_writer_count() < 1 {
            if monotonic_ns() > give_up {
                bail!("the Zenoh bridges did not connect within 15 s");
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        let measured = ping_pong(
            &mut endpoint,
            std::slice::from_mut(&mut peer),
            warmup,
            iterations,
        )?;
        peer.finish()?;
        controller_side.finish(Duration::from_secs(5))?;
        plant_side.finish(Duration::from_secs(5))?;
        Ok(measured)
    })();
    let _ = std::fs::remove_dir_all(&dir);
    runtime::ipc::cleanup_instance(&instance)?;
    runtime::ipc::cleanup_instance(&local)?;
    result
}
