//! `old-protocol-peer RUN_ID`: opens an actor's side of run `RUN_ID`
//! claiming protocol version `PROTOCOL_VERSION + 1`, so the run's
//! `actor_to_replay` service exists with another version, prints `ready`,
//! and sleeps until killed (at most 120 s). A replay server started on
//! that run id afterwards must refuse it with a clear error.

use iceoryx2::prelude::ipc;
use protocol::transport::{ActorLink, RunId};
use std::io::Write;
use std::time::Duration;

fn main() {
    let run_id = std::env::args()
        .nth(1)
        .expect("usage: old-protocol-peer RUN_ID");
    let run_id = RunId::new(&run_id).expect("a valid run id");
    let _link = ActorLink::<ipc::Service>::open_with_version(
        &run_id,
        0,
        (32, 32, 3),
        Duration::from_millis(10),
        protocol::PROTOCOL_VERSION + 1,
    )
    .expect("open the services with the other version");
    println!("ready");
    std::io::stdout().flush().expect("stdout");
    std::thread::sleep(Duration::from_secs(120));
}
