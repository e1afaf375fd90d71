//! The wire scenario: hostile client processes attack a serving server while good clients
//! check every answer they get.

use std::process::Command;
use std::time::Duration;

use serde::Serialize;
use srpo_tests::procs::Proc;

use crate::hostile::HostileReport;
use crate::rig::{Good, Rig, SERVICE};

/// The wire scenario's figures.
#[derive(Debug, Serialize)]
pub struct WireReport {
    /// Seconds the attack ran.
    pub seconds: f64,
    /// Each hostile process's report.
    pub hostile: Vec<HostileReport>,
    /// Hostile requests sent, all processes.
    pub hostile_sent: u64,
    /// Hostile answers that were wrong or missing: must be 0.
    pub hostile_failures: u64,
    /// Typed error answers the hostile clients got.
    pub typed_errors: u64,
    /// The good clients' results.
    pub good: Vec<Good>,
    /// Server crashes (not running at the end, or not exiting 0 on SIGTERM): must be 0.
    pub server_crashes: u64,
    /// Requests the server answered in all.
    pub server_requests: u64,
    /// Of which error statuses.
    pub server_errors: u64,
    /// Whether the scenario passed.
    pub pass: bool,
}

/// Runs `hostile` attacking processes for `seconds` next to two good clients.
pub fn run(rig: &Rig, seconds: f64, hostile: usize) -> Result<WireReport, String> {
    rig.write_model(1, 1)?;
    let mut server = rig.server("server.log");
    let good = vec![
        rig.good_client("good-spin", 1, "spin", false),
        rig.good_client("good-block", 2, "block", false),
    ];
    let exe = std::env::current_exe().map_err(|e| e.to_string())?;
    let attackers: Vec<Proc> = (0..hostile)
        .map(|i| {
            let mut cmd = Command::new(&exe);
            cmd.args(["hostile-client", "--service", SERVICE])
                .args(["--seconds", &seconds.to_string(), "--seed", &i.to_string()])
                .args(rig.env.args());
            Proc::spawn(
                "hostile client",
                cmd,
                &rig.logs.join(format!("hostile-{i}.log")),
            )
        })
        .collect();
    let mut reports = Vec::new();
    for p in attackers {
        let (ok, out) = p.finish(Duration::from_secs_f64(seconds + 60.0));
        let r: HostileReport = serde_json::from_str(out.trim())
            .map_err(|e| format!("hostile client (exit ok {ok}) printed {out:?}: {e}"))?;
        reports.push(r);
    }
    let good = rig.finish_good(good);
    let mut observer = rig.observer()?;
    let status = observer.status().map_err(|e| format!("status: {e}"))?;
    drop(observer);
    let alive = matches!(server.child.try_wait(), Ok(None));
    let clean_exit = alive && server.terminate(Duration::from_secs(10));
    let hostile_sent = reports.iter().map(|r| r.sent).sum();
    let hostile_failures = reports.iter().map(|r| r.failures).sum();
    let typed_errors = reports
        .iter()
        .flat_map(|r| r.attacks.values())
        .flat_map(|t| t.answered.iter())
        .filter(|(name, _)| **name != "ok")
        .map(|(_, n)| n)
        .sum();
    let server_crashes = u64::from(!clean_exit);
    let pass = server_crashes == 0
        && hostile_failures == 0
        && reports.iter().all(|r| r.future_protocol_refused)
        && good
            .iter()
            .all(|g| g.exit_ok && g.wrong == 0 && g.errors == 0 && g.ok > 0);
    Ok(WireReport {
        seconds,
        hostile: reports,
        hostile_sent,
        hostile_failures,
        typed_errors,
        good,
        server_crashes,
        server_requests: status.requests,
        server_errors: status.errors,
        pass,
    })
}
