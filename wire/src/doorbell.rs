//! Doorbells: the wake-ups of block mode, one datagram on a Linux abstract Unix socket.
//!
//! iceoryx2 0.10's events broadcast (every listener of `NAME/wake-clients` wakes on every
//! answer) and cost about three times the syscalls of a blocking socket round trip. A doorbell
//! is one socket per waiting process, named from the service and the process's iceoryx2 port
//! id, so an answer wakes only the client it is for, with one `sendto` on the server and one
//! `recv` in the client. The data still travels through iceoryx2's shared memory; the byte only
//! says "look now".
//!
//! Abstract names leave no file behind: a killed process's doorbell vanishes with it, and a
//! ring to a missing or full doorbell fails at once without blocking the ringer (a full one
//! already holds a wake-up). The names hash the iceoryx2 prefix and root, so domains stay
//! apart here as in iceoryx2.
//!
//! Who rings whom:
//! - a client sets [`FLAG_DOORBELL`](crate::FLAG_DOORBELL) on requests it will sleep for and
//!   binds [`DoorbellNames::client`] with its client port's id; the server rings it after the
//!   answer is sent;
//! - a blocking server binds [`DoorbellNames::server`]; clients ring it after each request
//!   and fall back to iceoryx2's `NAME/wake-server` event when it does not answer (a
//!   replacement server that has not bound it yet, or an older server).

use std::io::{self, ErrorKind};
use std::os::fd::AsRawFd;
use std::os::linux::net::SocketAddrExt;
use std::os::unix::net::{SocketAddr, UnixDatagram};
use std::time::Duration;

use iceoryx2::prelude::{Config, SemanticString};
use iceoryx2_bb_posix::file_descriptor::{FileDescriptor, FileDescriptorBased};
use iceoryx2_bb_posix::file_descriptor_set::SynchronousMultiplexing;

/// The doorbell addresses of one service.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DoorbellNames {
    key: u64,
}

impl DoorbellNames {
    /// The names of `service` under the iceoryx2 configuration `config` (its prefix and root
    /// path, so another domain's service of the same name has other doorbells).
    pub fn new(config: &Config, service: &str) -> Self {
        let root = config.global.root_path();
        let mut key = Fnv::default();
        key.write(config.global.prefix.as_bytes());
        key.write(b"\0");
        key.write(root.as_bytes());
        key.write(b"\0");
        key.write(service.as_bytes());
        DoorbellNames { key: key.0 }
    }

    /// The blocking server's doorbell.
    pub fn server(&self) -> io::Result<SocketAddr> {
        SocketAddr::from_abstract_name(format!("srpo-doorbell/{:016x}/server", self.key))
    }

    /// The doorbell of the client whose iceoryx2 client port id is `client_id`. Written into
    /// a stack buffer: the server names one per answer, and the request path allocates nothing.
    pub fn client(&self, client_id: u128) -> io::Result<SocketAddr> {
        const PREFIX: &[u8] = b"srpo-doorbell/";
        let mut name = [0u8; PREFIX.len() + 16 + 1 + 32];
        name[..PREFIX.len()].copy_from_slice(PREFIX);
        let (key, rest) = name[PREFIX.len()..].split_at_mut(16);
        hex(u128::from(self.key), key);
        rest[0] = b'/';
        hex(client_id, &mut rest[1..]);
        SocketAddr::from_abstract_name(name)
    }
}

/// Writes the low `out.len()` hex digits of `v` into `out`, most significant first (`{:0Nx}`).
fn hex(mut v: u128, out: &mut [u8]) {
    for d in out.iter_mut().rev() {
        *d = b"0123456789abcdef"[(v & 0xf) as usize];
        v >>= 4;
    }
}

/// FNV-1a, 64 bits: a hash every language can compute the same way (a Python client may ring
/// too), unlike std's, which may change between Rust releases.
struct Fnv(u64);

impl Default for Fnv {
    fn default() -> Self {
        Fnv(0xcbf2_9ce4_8422_2325)
    }
}

impl Fnv {
    fn write(&mut self, bytes: &[u8]) {
        for b in bytes {
            self.0 ^= u64::from(*b);
            self.0 = self.0.wrapping_mul(0x0100_0000_01b3);
        }
    }
}

/// The receiving end: a bound socket one process sleeps on.
pub struct Doorbell {
    socket: UnixDatagram,
    /// The socket's descriptor as iceoryx2 sees it, so a [`WaitSet`](iceoryx2::waitset) can
    /// wait on it beside iceoryx2 listeners (non-owning: `socket` closes it).
    fd: FileDescriptor,
    /// The receive timeout the socket has now (set only when it must change: a syscall).
    timeout: std::cell::Cell<Option<Duration>>,
}

impl std::fmt::Debug for Doorbell {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Doorbell")
            .field("addr", &self.socket.local_addr().ok())
            .finish()
    }
}

impl Doorbell {
    /// Binds `addr`; `ErrorKind::AddrInUse` when another process holds it (a server being
    /// replaced).
    pub fn bind(addr: &SocketAddr) -> io::Result<Self> {
        let socket = UnixDatagram::bind_addr(addr)?;
        let fd = FileDescriptor::non_owning_new(socket.as_raw_fd())
            .ok_or_else(|| io::Error::other("the doorbell socket has no valid descriptor"))?;
        Ok(Doorbell {
            socket,
            fd,
            timeout: std::cell::Cell::new(None),
        })
    }

    /// Sleeps until a ring or for `timeout` (at least 1 µs); whether it rang. A ring that came
    /// before the call returns at once, so a wake-up sent between "nothing yet" and the sleep
    /// is never lost.
    pub fn wait(&self, timeout: Duration) -> io::Result<bool> {
        let timeout = timeout.max(Duration::from_micros(1));
        // keep the socket's timeout while it is near the wanted one (a syscall to change): it
        // only bounds the sleep, the caller loops until its own deadline
        if self
            .timeout
            .get()
            .is_none_or(|t| t > timeout || t < timeout / 2)
        {
            self.socket.set_read_timeout(Some(timeout))?;
            self.timeout.set(Some(timeout));
        }
        let mut byte = [0u8; 1];
        match self.socket.recv(&mut byte) {
            Ok(_) => Ok(true),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::TimedOut) => Ok(false),
            Err(e) if e.kind() == ErrorKind::Interrupted => Ok(false),
            Err(e) => Err(e),
        }
    }

    /// Takes one pending ring without sleeping, for a process whose waitset said the socket
    /// is readable (see [`for_waitset`](Self::for_waitset)); whether there was one. One per
    /// wake-up is enough: the waitset reports the socket again while rings remain, and taking
    /// them all would cost a syscall that finds none.
    pub fn take(&self) -> io::Result<bool> {
        let mut byte = [0u8; 1];
        match self.socket.recv(&mut byte) {
            Ok(_) => Ok(true),
            Err(e) if matches!(e.kind(), ErrorKind::WouldBlock | ErrorKind::Interrupted) => {
                Ok(false)
            }
            Err(e) => Err(e),
        }
    }

    /// Makes the socket non-blocking for good, for a process that only [`take`](Self::take)s
    /// rings after a waitset said it is readable; [`wait`](Self::wait) then returns at once.
    pub fn for_waitset(self) -> io::Result<Self> {
        self.socket.set_nonblocking(true)?;
        Ok(self)
    }
}

impl FileDescriptorBased for Doorbell {
    fn file_descriptor(&self) -> &FileDescriptor {
        &self.fd
    }
}

impl SynchronousMultiplexing for Doorbell {}

/// Why a ring did not arrive.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum RingError {
    /// Nobody has that doorbell (the process is gone, or never bound it).
    NoDoorbell,
    /// Another socket error.
    Other(ErrorKind),
}

/// The ringing end: an unbound, non-blocking socket (a full doorbell never stalls the ringer).
#[derive(Debug)]
pub struct Ringer {
    socket: UnixDatagram,
}

impl Ringer {
    /// A new ringer.
    pub fn new() -> io::Result<Self> {
        let socket = UnixDatagram::unbound()?;
        socket.set_nonblocking(true)?;
        Ok(Ringer { socket })
    }

    /// Rings `addr`. A full doorbell counts as rung: it already holds a wake-up.
    pub fn ring(&self, addr: &SocketAddr) -> Result<(), RingError> {
        match self.socket.send_to_addr(&[1], addr) {
            Ok(_) => Ok(()),
            Err(e) if e.kind() == ErrorKind::WouldBlock => Ok(()),
            Err(e)
                if matches!(
                    e.kind(),
                    ErrorKind::ConnectionRefused
                        | ErrorKind::NotFound
                        | ErrorKind::AddrNotAvailable
                ) =>
            {
                Err(RingError::NoDoorbell)
            }
            Err(e) => Err(RingError::Other(e.kind())),
        }
    }
}

#[cfg(test)]
mod tests {
    use std::time::Instant;

    use super::*;

    fn names(service: &str) -> DoorbellNames {
        let config = crate::iceoryx_config(Some("doorbell-unit"), None).expect("config");
        DoorbellNames::new(&config, &format!("{service}/{}", std::process::id()))
    }

    #[test]
    fn a_ring_wakes_the_sleeper_and_an_earlier_ring_is_kept() {
        let names = names("wake");
        let bell = Doorbell::bind(&names.client(7).expect("addr")).expect("bind");
        let ringer = Ringer::new().expect("ringer");
        assert!(!bell.wait(Duration::from_millis(1)).expect("wait"));
        ringer.ring(&names.client(7).expect("addr")).expect("ring");
        // rung before the sleep: not lost
        assert!(bell.wait(Duration::from_secs(10)).expect("wait"));
        let t = Instant::now();
        std::thread::scope(|s| {
            s.spawn(|| {
                std::thread::sleep(Duration::from_millis(20));
                ringer.ring(&names.client(7).expect("addr")).expect("ring");
            });
            assert!(bell.wait(Duration::from_secs(30)).expect("wait"));
        });
        assert!(t.elapsed() < Duration::from_secs(30));
    }

    #[test]
    fn rings_to_nobody_fail_at_once_and_a_full_bell_counts_as_rung() {
        let names = names("nobody");
        let ringer = Ringer::new().expect("ringer");
        assert_eq!(
            ringer.ring(&names.client(99).expect("addr")),
            Err(RingError::NoDoorbell)
        );
        let bell = Doorbell::bind(&names.server().expect("addr")).expect("bind");
        for _ in 0..10_000 {
            ringer.ring(&names.server().expect("addr")).expect("ring");
        }
        let bell = bell.for_waitset().expect("non-blocking");
        let mut n = 0;
        while bell.take().expect("take") {
            n += 1;
        }
        assert!(n > 0 && n < 10_000, "{n} rings queued");
    }

    #[test]
    fn a_held_name_cannot_be_bound_twice_and_is_free_once_dropped() {
        let names = names("held");
        let addr = names.server().expect("addr");
        let first = Doorbell::bind(&addr).expect("bind");
        let second = Doorbell::bind(&addr).map(|_| ());
        assert_eq!(second.map_err(|e| e.kind()), Err(ErrorKind::AddrInUse));
        drop(first);
        Doorbell::bind(&addr).expect("bind after drop");
    }

    #[test]
    fn client_names_are_the_formatted_ones() {
        let n = names("format");
        let id = 0x0123_4567_89ab_cdef_0011_2233_4455_6677_u128;
        let want = format!("srpo-doorbell/{:016x}/{id:032x}", n.key);
        let got = n.client(id).expect("addr");
        assert_eq!(got.as_abstract_name(), Some(want.as_bytes()));
    }

    #[test]
    fn names_differ_by_domain_root_and_service() {
        let a = crate::iceoryx_config(Some("a"), None).expect("config");
        let b = crate::iceoryx_config(Some("b"), None).expect("config");
        let r =
            crate::iceoryx_config(Some("a"), Some(std::path::Path::new("/tmp/x"))).expect("config");
        let n = |c: &Config, s: &str| DoorbellNames::new(c, s);
        assert_ne!(n(&a, "s"), n(&b, "s"));
        assert_ne!(n(&a, "s"), n(&r, "s"));
        assert_ne!(n(&a, "s"), n(&a, "t"));
        assert_eq!(n(&a, "s"), n(&a, "s"));
    }
}
