//! The two stand-ins of a bridge between hosts (the `bridge` crate): each
//! plays, on its own host, the processes that run on the other.
//!
//! - [`RemoteActorsLink`], on the learner's host, plays the actors of
//!   another host: it publishes their transitions into `actor_to_replay`
//!   with the header exactly as their own link stamped it (actor id,
//!   incarnation, sequence), one publisher per remote actor, so the replay
//!   server keeps one stream per actor, counts a transition lost on the way
//!   as a sequence gap and shares its reads among them as among local
//!   actors; and it receives the parameter blobs as an actor does.
//! - [`ActorHostLink`], on an actor host, plays the replay server and the
//!   learner: it takes that host's transitions off `actor_to_replay` and
//!   publishes the learner's blobs into `learner_to_actor` with their
//!   header unchanged (version, incarnation), so the actors there apply
//!   them as from a local learner.

use super::*;
use std::collections::HashMap;

/// The learner host's side of a bridge: remote actors' transitions in,
/// parameters out.
pub struct RemoteActorsLink<S: Service> {
    transitions: PubSub<S, [u8], TransitionHeader>,
    transitions_service: String,
    /// One publisher per remote actor id.
    publishers: HashMap<u32, Publisher<S, [u8], TransitionHeader>>,
    params: Subscriber<S, [u8], ParamsHeader>,
    params_service: String,
    replay_wake: Notifier<S>,
    insert_timeout: Duration,
    gave_up: Arc<AtomicU64>,
    params_received: u64,
    termination: Termination,
    _factories: (PubSub<S, [u8], ParamsHeader>, EventFactory<S>),
    node: Node<S>,
}

impl<S: Service> RemoteActorsLink<S> {
    /// Opens the services as node `<run_id>/<role>`. A forwarded
    /// transition waits up to `insert_timeout` while the replay server's
    /// queue for its actor is full (as the actor itself would), then is
    /// dropped ([`Delivery::Backpressure`]).
    pub fn open(
        run_id: &RunId,
        role: &str,
        insert_timeout: Duration,
    ) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, role)?;
        let t = open_transitions(&node, run_id, PROTOCOL_VERSION)?;
        let p = open_params(&node, run_id)?;
        let w = open_event(&node, run_id, Channel::ReplayWake)?;
        let params = params_subscriber(&p)?;
        let replay_wake = notifier(&w)?;
        Ok(Self {
            transitions: t.factory,
            transitions_service: t.name,
            publishers: HashMap::new(),
            params,
            params_service: p.name,
            replay_wake,
            insert_timeout,
            gave_up: Arc::new(AtomicU64::new(0)),
            params_received: 0,
            termination: Termination::default(),
            _factories: (p.factory, w.factory),
            node,
        })
    }

    /// Publishes one remote transition, `header` as it came (its
    /// `payload_bytes()` must be `payload.len()`: checked by the caller,
    /// which counts a mismatch as malformed). The first transition of an
    /// actor id opens its publisher and gives a running replay server 50 ms
    /// to connect to it.
    pub fn forward(
        &mut self,
        header: &TransitionHeader,
        payload: &[u8],
    ) -> Result<Delivery, TransportError> {
        let publisher = match self.publishers.entry(header.actor_id) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(v) => {
                let p = transition_publisher(
                    &self.transitions,
                    &self.transitions_service,
                    payload.len().max(1),
                    AllocationStrategy::PowerOfTwo,
                    self.insert_timeout,
                    &self.gave_up,
                )?;
                if self.transitions.dynamic_config().number_of_subscribers() > 0 {
                    let _ = self.replay_wake.notify();
                    std::thread::sleep(CONNECT_GRACE);
                }
                v.insert(p)
            }
        };
        let mut sample =
            publisher
                .loan_slice_uninit(payload.len())
                .map_err(|e| TransportError::Loan {
                    service: self.transitions_service.clone(),
                    len: payload.len(),
                    source: e.into(),
                })?;
        *sample.user_header_mut() = *header;
        let sample = sample.write_from_slice(payload);
        send_transition(
            sample,
            &self.gave_up,
            &self.replay_wake,
            &self.transitions_service,
        )
    }

    /// Remote actor ids seen so far.
    pub fn actors(&self) -> usize {
        self.publishers.len()
    }

    /// The newest parameters published since the last call, if any.
    pub fn latest_params(&mut self) -> Result<Option<ParamsSample<S>>, TransportError> {
        newest_params(
            &self.params,
            &self.params_service,
            &mut self.params_received,
        )
    }

    /// `true` once SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.termination.requested(&self.node)
    }
}

/// An actor host's side of a bridge: its actors' transitions out, the
/// learner's parameters in.
pub struct ActorHostLink<S: Service> {
    transitions: Subscriber<S, [u8], TransitionHeader>,
    wake: Listener<S>,
    params: Publisher<S, [u8], ParamsHeader>,
    transitions_service: String,
    params_service: String,
    wake_service: String,
    termination: Termination,
    _factories: ActorFactories<S>,
    node: Node<S>,
}

impl<S: Service> ActorHostLink<S> {
    /// Opens the services as node `<run_id>/<role>`, for parameter blobs of
    /// about `param_bytes` (larger ones grow the segment).
    pub fn open(run_id: &RunId, role: &str, param_bytes: usize) -> Result<Self, TransportError> {
        let node = open_node::<S>(run_id, role)?;
        let t = open_transitions(&node, run_id, PROTOCOL_VERSION)?;
        let p = open_params(&node, run_id)?;
        let w = open_event(&node, run_id, Channel::ReplayWake)?;
        let transitions = transitions_subscriber(&t)?;
        let params = params_publisher(&p, param_bytes)?;
        let wake = listener(&w)?;
        Ok(Self {
            transitions,
            wake,
            params,
            transitions_service: t.name,
            params_service: p.name,
            wake_service: w.name,
            termination: Termination::default(),
            _factories: (t.factory, p.factory, w.factory),
            node,
        })
    }

    /// The next transition of an actor of this host, if one is queued.
    pub fn recv_transition(&self) -> Result<Option<TransitionSample<S>>, TransportError> {
        receive_transition(&self.transitions, &self.transitions_service)
    }

    /// Waits up to `timeout` for an actor's wake-up (a transition sent).
    pub fn wait(&self, timeout: Duration) -> Result<u64, TransportError> {
        wait_on(&self.wake, timeout, &self.wake_service)
    }

    /// Publishes a blob to this host's actors with `header` as the learner
    /// stamped it (`blob_len` set to `blob.len()`); returns how many
    /// actors it reached.
    pub fn publish_params(
        &self,
        header: &ParamsHeader,
        blob: &[u8],
    ) -> Result<usize, TransportError> {
        let mut sample =
            self.params
                .loan_slice_uninit(blob.len())
                .map_err(|e| TransportError::Loan {
                    service: self.params_service.clone(),
                    len: blob.len(),
                    source: e.into(),
                })?;
        *sample.user_header_mut() = ParamsHeader {
            blob_len: blob.len() as u64,
            ..*header
        };
        sample
            .write_from_slice(blob)
            .send()
            .map_err(|e| TransportError::Send {
                service: self.params_service.clone(),
                source: e.into(),
            })
    }

    /// Connects newly started actors (hands them the newest blob) and
    /// their publishers.
    pub fn update_connections(&self) -> Result<(), TransportError> {
        self.params
            .update_connections()
            .map_err(|e| TransportError::Send {
                service: self.params_service.clone(),
                source: e.into(),
            })?;
        self.transitions
            .update_connections()
            .map_err(|e| TransportError::Receive {
                service: self.transitions_service.clone(),
                source: e.into(),
            })
    }

    /// `true` once SIGINT or SIGTERM arrived.
    pub fn termination_requested(&self) -> bool {
        self.termination.requested(&self.node)
    }
}
