//! `srpo-wakeups`: what block mode's wake-up costs by itself, for each way a process could
//! sleep until another wakes it. A round trip is one wake-up each way between this process and
//! an echo child (this binary again), one every `--gap-us`, so both sides are asleep and cold
//! when it starts, as a controller at a fixed rate finds them. Kinds, interleaved round by
//! round:
//! - `doorbell`: `srpo_wire::doorbell` (an abstract Unix datagram socket per sleeper), what
//!   block mode sleeps on;
//! - `iox-event`: iceoryx2 0.10's recommended inter-process event (Unix datagram socket and a
//!   counting bit set in shared memory), what its event services use;
//! - `iox-semaphore`: iceoryx2's semaphore event (a process-shared semaphore and a bit set in
//!   shared memory), waited on without a timeout: its timed wait polls (see [`Kind::timed`]);
//! - `semaphore`: a named POSIX semaphore per sleeper (`iceoryx2_bb_posix`'s, on the realtime
//!   clock), waited on with a timeout: on that clock its timed wait is glibc's
//!   `sem_timedwait`, a futex wait that the kernel times;
//! - `uds`: a Unix stream socket carrying a request and an answer of the wire's sizes (the
//!   transport of `srpo-bench`'s UDS rows, without the forward).
#![forbid(unsafe_code)]

use std::io::{ErrorKind, Read, Write};
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixListener, UnixStream};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::time::{Duration, Instant};

use anyhow::{Context, Result, anyhow, bail};
use clap::{Parser, ValueEnum};
use hdrhistogram::Histogram;
use iceoryx2::prelude::SemanticString;
use iceoryx2_bb_lock_free::mpmc::bit_set::RelocatableBitSet;
use iceoryx2_bb_posix::permission::Permission;
use iceoryx2_bb_posix::semaphore::{
    ClockType, CreationMode, NamedSemaphore, NamedSemaphoreBuilder, SemaphoreInterface,
    SemaphoreTimedWaitError, SemaphoreWaitError,
};
use iceoryx2_cal::event::event_state::EventActivation;
use iceoryx2_cal::event::{
    Event, EventId, FileName, Listener, ListenerBuilder, ListenerWaitError, NamedConceptBuilder,
    Notifier, NotifierBuilder, SemaphoreShmBitSet, UnixDatagramShmBitSet,
};
use srpo_benches::{new_hist, spawn, stop};
use srpo_wire::{Doorbell, DoorbellNames, Ringer};

/// Request and answer sizes of the `uds` kind: a request header with 17 observations, an
/// answer with 6 actions (HalfCheetah's dims, as `srpo-bench`'s UDS rows).
const UDS_REQUEST: usize = 32 + 17 * 4;
const UDS_ANSWER: usize = 32 + 6 * 4;

/// How long one round trip may take before the run fails (a hang, not a slow machine).
const HANG: Duration = Duration::from_secs(10);

/// The event id that ends an echo's round; round trips notify id 0.
const STOP_EVENT: EventId = EventId::new(1);

/// Wake-up round trips between two processes, for each way of sleeping, side by side.
#[derive(Debug, Parser)]
#[command(name = "srpo-wakeups", version)]
struct Cli {
    /// Round trips per kind and round.
    #[arg(long, default_value_t = 2000, value_parser = clap::value_parser!(u64).range(1..))]
    n: u64,
    /// Rounds; each runs every kind once, in turn.
    #[arg(long, default_value_t = 3, value_parser = clap::value_parser!(u64).range(1..))]
    rounds: u64,
    /// Time from the start of one round trip to the next, µs (1000: a 1 kHz controller).
    #[arg(long, default_value_t = 1000)]
    gap_us: u64,
    /// The kinds to run.
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = Kind::value_variants().to_vec())]
    kinds: Vec<Kind>,
    /// Internal: run as the echo side of KIND under the name NAME.
    #[arg(long, num_args = 2, value_names = ["KIND", "NAME"], hide = true)]
    echo: Vec<String>,
}

/// A way to sleep until woken.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
enum Kind {
    /// srpo_wire's doorbell: an abstract Unix datagram socket per sleeper.
    Doorbell,
    /// iceoryx2's recommended event: Unix datagram socket plus a bit set in shared memory.
    IoxEvent,
    /// iceoryx2's semaphore event: a process-shared semaphore plus a bit set in shared memory.
    IoxSemaphore,
    /// A named POSIX semaphore per sleeper, its timed waits kept by the kernel.
    Semaphore,
    /// A Unix stream socket carrying the request and the answer.
    Uds,
}

impl Kind {
    /// Whether its waits take a timeout that the kernel keeps. iceoryx2's semaphore event
    /// waits with a timeout by polling (`AdaptiveWait`: yields, then sleeps of growing
    /// length), which would time the polling, so both sides block without one.
    fn timed(self) -> bool {
        self != Kind::IoxSemaphore
    }

    fn name(self) -> &'static str {
        match self {
            Kind::Doorbell => "doorbell",
            Kind::IoxEvent => "iox-event",
            Kind::IoxSemaphore => "iox-semaphore",
            Kind::Semaphore => "semaphore",
            Kind::Uds => "uds",
        }
    }
}

/// How a sleep ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Woke {
    /// Woken by the other side.
    Yes,
    /// The timeout passed first.
    No,
    /// The bench ended the round ([`Side::finish`]).
    Stop,
}

/// One side of a connection: wakes the other side, and sleeps until it is woken.
trait Side {
    fn wake(&mut self) -> Result<()>;
    /// Sleeps until woken or `timeout` (`None`: no timeout).
    fn sleep(&mut self, timeout: Option<Duration>) -> Result<Woke>;
    /// Tells an echo that sleeps without a timeout that the round is over.
    fn finish(&mut self) -> Result<()> {
        Ok(())
    }
}

/// The doorbell kind: each side binds its own and rings the other's.
struct Bells {
    mine: Doorbell,
    theirs: SocketAddr,
    ringer: Ringer,
}

impl Bells {
    fn new(name: &str, echo: bool) -> Result<Self> {
        let config = srpo_wire::iceoryx_config(Some(name), None).map_err(|e| anyhow!(e))?;
        let names = DoorbellNames::new(&config, name);
        let (mine, theirs) = if echo {
            (names.server()?, names.client(1)?)
        } else {
            (names.client(1)?, names.server()?)
        };
        Ok(Bells {
            mine: Doorbell::bind(&mine)?,
            theirs,
            ringer: Ringer::new()?,
        })
    }
}

impl Side for Bells {
    fn wake(&mut self) -> Result<()> {
        self.ringer
            .ring(&self.theirs)
            .map_err(|e| anyhow!("ringing the other side: {e:?}"))
    }
    fn sleep(&mut self, timeout: Option<Duration>) -> Result<Woke> {
        Ok(match self.mine.wait(timeout.unwrap_or(HANG))? {
            true => Woke::Yes,
            false => Woke::No,
        })
    }
}

/// An iceoryx2 event kind: each side creates its own listener and notifies the other's.
struct IoxEvent<E: Event<RelocatableBitSet>> {
    listener: E::Listener,
    notifier: E::Notifier,
}

/// The file names of this side's and the other side's object of a kind named by files.
fn side_files(name: &str, echo: bool) -> Result<(FileName, FileName)> {
    let file = |side: &str| {
        FileName::new(format!("{name}-{side}").as_bytes())
            .map_err(|e| anyhow!("the name {name}-{side}: {e:?}"))
    };
    Ok(if echo {
        (file("echo")?, file("bench")?)
    } else {
        (file("bench")?, file("echo")?)
    })
}

/// Opens the other side's object, retrying until it has made it or [`HANG`] has passed.
fn open_theirs<T, E: std::fmt::Debug>(
    what: &str,
    mut open: impl FnMut() -> Result<T, E>,
) -> Result<T> {
    let deadline = Instant::now() + HANG;
    loop {
        match open() {
            Ok(t) => return Ok(t),
            Err(e) if Instant::now() > deadline => {
                bail!("the other side's {what} did not appear: {e:?}")
            }
            Err(_) => std::thread::sleep(Duration::from_millis(2)),
        }
    }
}

impl<E: Event<RelocatableBitSet>> IoxEvent<E> {
    fn new(name: &str, echo: bool) -> Result<Self> {
        let (mine, theirs) = side_files(name, echo)?;
        let listener = E::ListenerBuilder::new(&mine)
            .event_id_max(EventId::new(1))
            .create()
            .map_err(|e| anyhow!("creating the listener: {e:?}"))?;
        let notifier = open_theirs("listener", || E::NotifierBuilder::new(&theirs).open())?;
        Ok(IoxEvent { listener, notifier })
    }
}

impl<E: Event<RelocatableBitSet>> Side for IoxEvent<E> {
    fn wake(&mut self) -> Result<()> {
        self.notifier
            .notify(EventId::new(0))
            .map_err(|e| anyhow!("notifying: {e:?}"))
    }
    fn sleep(&mut self, timeout: Option<Duration>) -> Result<Woke> {
        let mut stop = false;
        let seen = |a: EventActivation| stop |= a.id == STOP_EVENT;
        let n = match timeout {
            Some(t) => self.listener.timed_wait(seen, t),
            None => self.listener.blocking_wait(seen),
        };
        match n {
            Ok(_) if stop => Ok(Woke::Stop),
            Ok(0) | Err(ListenerWaitError::InterruptSignal) => Ok(Woke::No),
            Ok(_) => Ok(Woke::Yes),
            Err(e) => bail!("waiting: {e:?}"),
        }
    }
    fn finish(&mut self) -> Result<()> {
        self.notifier
            .notify(STOP_EVENT)
            .map_err(|e| anyhow!("notifying the end: {e:?}"))
    }
}

/// The semaphore kind: each side creates its own named semaphore and posts the other's.
struct Sems {
    mine: NamedSemaphore,
    theirs: NamedSemaphore,
}

impl Sems {
    fn new(name: &str, echo: bool) -> Result<Self> {
        let (mine, theirs) = side_files(name, echo)?;
        // the realtime clock: on the monotonic one its timed wait polls like the event's
        let mine = NamedSemaphoreBuilder::new(&mine)
            .clock_type(ClockType::Realtime)
            .creation_mode(CreationMode::PurgeAndCreate)
            .permission(Permission::OWNER_READ | Permission::OWNER_WRITE)
            .create()
            .map_err(|e| anyhow!("creating the semaphore: {e:?}"))?;
        let theirs = open_theirs("semaphore", || {
            NamedSemaphoreBuilder::new(&theirs).open_existing()
        })?;
        Ok(Sems { mine, theirs })
    }
}

impl Side for Sems {
    fn wake(&mut self) -> Result<()> {
        self.theirs
            .post()
            .map_err(|e| anyhow!("posting the other side's semaphore: {e:?}"))
    }
    fn sleep(&mut self, timeout: Option<Duration>) -> Result<Woke> {
        match self.mine.timed_wait(timeout.unwrap_or(HANG)) {
            Ok(true) => Ok(Woke::Yes),
            Ok(false) => Ok(Woke::No),
            Err(SemaphoreTimedWaitError::SemaphoreWaitError(SemaphoreWaitError::Interrupt)) => {
                Ok(Woke::No)
            }
            Err(e) => bail!("waiting on the semaphore: {e:?}"),
        }
    }
}

/// The UDS kind: the bench writes a request and reads the answer; the echo the reverse.
struct Uds {
    stream: UnixStream,
    echo: bool,
}

impl Uds {
    fn new(name: &str, echo: bool) -> Result<Self> {
        let addr = SocketAddr::from_abstract_name(format!("srpo-wakeups/{name}"))?;
        let stream = if echo {
            open_theirs("socket", || UnixStream::connect_addr(&addr))?
        } else {
            UnixListener::bind_addr(&addr)?.accept()?.0
        };
        Ok(Uds { stream, echo })
    }

    fn sizes(&self) -> (usize, usize) {
        if self.echo {
            (UDS_ANSWER, UDS_REQUEST)
        } else {
            (UDS_REQUEST, UDS_ANSWER)
        }
    }
}

impl Side for Uds {
    fn wake(&mut self) -> Result<()> {
        let buf = [7u8; UDS_REQUEST];
        Ok(self.stream.write_all(&buf[..self.sizes().0])?)
    }
    fn sleep(&mut self, timeout: Option<Duration>) -> Result<Woke> {
        let mut buf = [0u8; UDS_REQUEST];
        let n = self.sizes().1;
        self.stream.set_read_timeout(timeout)?;
        let first = match self.stream.read(&mut buf[..n]) {
            // the bench closes its end when the round is over
            Ok(0) if self.echo => return Ok(Woke::Stop),
            Ok(0) => bail!("the echo closed the socket"),
            Ok(k) => k,
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::WouldBlock | ErrorKind::TimedOut | ErrorKind::Interrupted
                ) =>
            {
                return Ok(Woke::No);
            }
            Err(e) => return Err(e.into()),
        };
        // the rest of a message already begun
        self.stream.set_read_timeout(Some(HANG))?;
        self.stream.read_exact(&mut buf[first..n])?;
        Ok(Woke::Yes)
    }
}

fn side(kind: Kind, name: &str, echo: bool) -> Result<Box<dyn Side>> {
    Ok(match kind {
        Kind::Doorbell => Box::new(Bells::new(name, echo)?),
        Kind::IoxEvent => Box::new(IoxEvent::<UnixDatagramShmBitSet>::new(name, echo)?),
        Kind::IoxSemaphore => Box::new(IoxEvent::<SemaphoreShmBitSet>::new(name, echo)?),
        Kind::Semaphore => Box::new(Sems::new(name, echo)?),
        Kind::Uds => Box::new(Uds::new(name, echo)?),
    })
}

/// The echo side: wakes the bench each time it is woken, until the round's end (its stop
/// event, its closed socket, or SIGTERM), then exits through its destructors (iceoryx2's
/// events remove their files there). It sleeps the way the bench does: iceoryx2's events
/// without a timeout (their timed waits poll), the sockets with one.
fn echo(kind: &str, name: &str) -> Result<()> {
    let kind = Kind::from_str(kind, false).map_err(|e| anyhow!("--echo {kind}: {e}"))?;
    ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::Relaxed))
        .map_err(|e| anyhow!("installing the signal handler: {e}"))?;
    // a bench that died cannot end the round: leave with it
    let parent = std::os::unix::process::parent_id();
    std::thread::spawn(move || {
        while std::os::unix::process::parent_id() == parent {
            std::thread::sleep(Duration::from_millis(200));
        }
        std::process::exit(1);
    });
    let mut s = side(kind, name, true)?;
    let timeout = kind.timed().then_some(Duration::from_millis(20));
    while !INTERRUPTED.load(Ordering::Relaxed) {
        match s.sleep(timeout)? {
            Woke::Yes => s.wake()?,
            Woke::No => {}
            Woke::Stop => break,
        }
    }
    Ok(())
}

/// Sleeps until woken; an error after [`HANG`] where the kind has timed waits.
fn sleep_for_answer(kind: Kind, s: &mut dyn Side) -> Result<()> {
    match s.sleep(kind.timed().then_some(HANG))? {
        Woke::Yes => Ok(()),
        Woke::No | Woke::Stop => bail!("not woken within {HANG:?}"),
    }
}

/// User plus system CPU time of process `pid` so far, in clock ticks (`/proc/PID/stat`).
fn cpu_ticks(pid: u32) -> Result<u64> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat"))?;
    // the fields after the command name, which may hold spaces: state is field 3, utime 14
    let rest = stat
        .rsplit_once(')')
        .map(|(_, r)| r)
        .ok_or_else(|| anyhow!("/proc/{pid}/stat: no command name"))?;
    let field = |i: usize| -> Result<u64> {
        rest.split_whitespace()
            .nth(i - 3)
            .and_then(|v| v.parse().ok())
            .ok_or_else(|| anyhow!("/proc/{pid}/stat: no field {i}"))
    };
    Ok(field(14)? + field(15)?)
}

/// One round of `kind`: `n` round trips, one every `gap`, after one untimed round trip that
/// proves both sides are up.
/// One round's figures.
struct Round {
    hist: Histogram<u64>,
    /// CPU of both processes over the timed round trips, clock ticks.
    cpu_ticks: u64,
}

/// Round trips completed so far, for the watchdog (iceoryx2's semaphore waits have no timeout).
static PROGRESS: AtomicU64 = AtomicU64::new(0);

/// Set by SIGINT, SIGTERM or SIGHUP: the round ends after its current round trip and stops its
/// echo, so both sides' events remove their files (an exit from the handler would skip that).
static INTERRUPTED: AtomicBool = AtomicBool::new(false);

/// The round trips of one round on the bench's side `s` of an echo `echo_pid`.
fn time_round(kind: Kind, s: &mut dyn Side, echo_pid: u32, n: u64, gap: Duration) -> Result<Round> {
    // the first wake-up until the echo is listening (a doorbell not bound yet fails)
    let deadline = Instant::now() + HANG;
    while let Err(e) = s.wake() {
        if Instant::now() > deadline {
            return Err(e.context("the echo side never came up"));
        }
        std::thread::sleep(Duration::from_millis(2));
    }
    sleep_for_answer(kind, s)?;
    let cpu = || -> Result<u64> { Ok(cpu_ticks(std::process::id())? + cpu_ticks(echo_pid)?) };
    let cpu0 = cpu()?;
    let mut hist = new_hist();
    let mut next = Instant::now() + gap;
    for _ in 0..n {
        if let Some(d) = next.checked_duration_since(Instant::now()) {
            std::thread::sleep(d);
        }
        next += gap;
        let t = Instant::now();
        s.wake()?;
        sleep_for_answer(kind, s)?;
        hist.saturating_record(t.elapsed().as_nanos() as u64);
        PROGRESS.fetch_add(1, Ordering::Relaxed);
        if INTERRUPTED.load(Ordering::Relaxed) {
            bail!("interrupted");
        }
    }
    let cpu_ticks = cpu()? - cpu0;
    Ok(Round { hist, cpu_ticks })
}

/// One round of `kind`: `n` round trips, one every `gap`, after one untimed round trip that
/// proves both sides are up.
fn round(kind: Kind, name: &str, n: u64, gap: Duration) -> Result<Round> {
    let exe = std::env::current_exe()?;
    let mut cmd = Command::new(exe);
    cmd.args(["--echo", kind.name(), name]);
    let child = spawn(cmd)?;
    let echo_pid = child.id();
    let result = side(kind, name, false).and_then(|mut s| {
        let timed = time_round(kind, s.as_mut(), echo_pid, n, gap);
        // also after an error: an echo that waits without a timeout ends only on this
        let finished = s.finish();
        timed.and_then(|r| finished.map(|()| r))
    });
    stop(child);
    result.with_context(|| format!("{} round trips", kind.name()))
}

/// Ends the process when no round trip completes for [`HANG`] (the echo children leave with
/// it: they watch their parent).
fn watchdog() {
    std::thread::spawn(|| {
        let mut last = u64::MAX;
        loop {
            std::thread::sleep(HANG);
            let now = PROGRESS.load(Ordering::Relaxed);
            if now == last {
                eprintln!("srpo-wakeups: no round trip finished within {HANG:?}; stopping");
                std::process::exit(1);
            }
            last = now;
        }
    });
}

fn us(h: &Histogram<u64>, q: f64) -> f64 {
    h.value_at_quantile(q) as f64 / 1e3
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    if let [kind, name] = cli.echo.as_slice() {
        return echo(kind, name);
    }
    ctrlc::set_handler(|| INTERRUPTED.store(true, Ordering::Relaxed))
        .map_err(|e| anyhow!("installing the signal handler: {e}"))?;
    watchdog();
    let gap = Duration::from_micros(cli.gap_us);
    // per kind: all round trips, the p50 of each round, CPU ticks
    let mut all: Vec<(Kind, Histogram<u64>, Vec<f64>, u64)> = cli
        .kinds
        .iter()
        .map(|&k| (k, new_hist(), Vec::new(), 0))
        .collect();
    for r in 0..cli.rounds {
        for (kind, total, p50s, ticks) in &mut all {
            let name = format!("wk{}r{r}{}", std::process::id(), kind.name());
            let round = match round(*kind, &name, cli.n, gap) {
                Ok(r) => r,
                // the round has stopped its echo and removed its files
                Err(_) if INTERRUPTED.load(Ordering::Relaxed) => {
                    eprintln!("srpo-wakeups: interrupted");
                    std::process::exit(130);
                }
                Err(e) => return Err(e),
            };
            p50s.push(us(&round.hist, 0.5));
            total.add(&round.hist)?;
            *ticks += round.cpu_ticks;
        }
    }
    println!(
        "Wake-up round trips between two processes, one every {} µs, {} per kind and round, {} rounds interleaved",
        cli.gap_us, cli.n, cli.rounds
    );
    println!();
    println!(
        "| kind | p50 µs | p90 µs | p99 µs | CPU µs per round trip, both sides | p50 per round µs |"
    );
    println!("|---|---:|---:|---:|---:|---|");
    for (kind, h, p50s, ticks) in &all {
        let rounds: Vec<String> = p50s.iter().map(|p| format!("{p:.2}")).collect();
        // /proc counts in USER_HZ, 100 a second on Linux
        let cpu_us = *ticks as f64 * 1e4 / h.len() as f64;
        println!(
            "| {} | {:.2} | {:.2} | {:.2} | {cpu_us:.1} | {} |",
            kind.name(),
            us(h, 0.5),
            us(h, 0.9),
            us(h, 0.99),
            rounds.join(" / ")
        );
    }
    Ok(())
}
