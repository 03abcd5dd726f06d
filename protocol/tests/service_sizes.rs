//! Service sizes: whichever process creates a run's services sizes them
//! for its `run.actors` (`size_services_for`); a process sized for more
//! actors opens them as they are, and a port beyond the creator's size is
//! refused when it is made. A test binary of its own: the size is
//! process-wide.

use iceoryx2::prelude::*;
use protocol::transport::{ActorLink, ReplayLink, RunId, size_services_for};
use std::time::Duration;

#[test]
fn the_creator_sizes_the_services_and_others_open_them_as_they_are() {
    let run_id = RunId::new(&format!("sizes-{}", std::process::id())).unwrap();
    // Created for 1 training actor and the evaluator: 2 * (1 + 1) + 8 = 12
    // actor ports (each twice, for a restart beside a dead incarnation,
    // and room for tools).
    size_services_for(1);
    let _replay = ReplayLink::<local::Service>::open(&run_id, 1024).unwrap();
    // Sized for 256 actors, this process used to require as much of an
    // existing service and failed to open it; it now opens it as it is.
    size_services_for(256);
    let open = |id: u32| {
        ActorLink::<local::Service>::open(&run_id, id, (8, 8, 3), Duration::from_millis(10))
    };
    let links: Vec<_> = (0..12)
        .map(|id| open(id).unwrap_or_else(|e| panic!("actor {id}: {e:#}")))
        .collect();
    let err = match open(12) {
        Ok(_) => panic!("a 13th actor port on a service sized for 12"),
        Err(e) => format!("{e:#}"),
    };
    assert!(
        err.contains("publisher port") && err.contains("actor_to_replay"),
        "{err}"
    );
    // A port freed is a port to take.
    drop(links);
    open(12).unwrap_or_else(|e| panic!("after the others left: {e:#}"));
}
