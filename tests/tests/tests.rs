//! One integration-test binary (one link on a 2-core machine), a module per purpose.

/// docs/ARCHITECTURE.md's crate map against `cargo metadata`.
mod architecture;
/// `srpo-bench` end to end: every policy kind in its markdown, JSON and PNG output.
mod bench_cli;
/// The C and C++ clients (scripts/build-c-examples.sh builds them): golden actions, bad
/// input, a replaced server, valgrind, the C++ controller's loop.
mod c_client;
/// Hostile and mutated model files: every one a typed error, no panic, bounded memory.
mod corpus;
/// The forward pass against PyTorch's golden outputs, through both import paths.
mod golden;
/// `act` allocates nothing in steady state.
mod no_alloc;
/// The server as an operator runs it: a config file, the Prometheus endpoint scraped while
/// clients run, bad config files refused before anything starts.
mod operations;
/// `srpo-torture`'s scenarios in short: hostile wire clients, kill -9 faults, a soak; the
/// server's access rules.
mod reliability;
/// Hot reload: versions swapped under load, faulty files rejected, pin / unpin / rollback.
mod reload;
/// Write → read round trips and the atomic writer.
mod roundtrip;
/// The diffusion samplers served: equal to in-process, files they cannot use refused.
mod samplers;
/// The server as a child process with real clients: correctness under load, bad input,
/// killed clients and servers, shutdown.
mod serving;
/// Streaming mode: 3 sources × 10k observations, batched requests in both modes, late
/// subscribers.
mod streaming;
/// The trainer end to end: toys, Pendulum, resume, upstream checkpoints, train while serving.
mod training;
/// The trainer's networks, losses and SRPO gradient against PyTorch's golden fixture; a 40-step
/// behaviour-stage run against PyTorch's, step by step; the upstream `.pth` checkpoints import.
mod training_golden;
