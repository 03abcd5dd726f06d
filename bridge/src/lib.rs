//! The bridge between hosts: a run's iceoryx2 services on one host joined
//! to the same run's services on another through a Zenoh session.
//!
//! iceoryx2 moves data between the processes of one host without a copy;
//! between hosts the data has to travel over the network, and Zenoh is the
//! transport made for that (iceoryx2's own tunnel uses it). One `bridge`
//! process runs on each side:
//!
//! - `bridge learner-host --listen tcp/ADDR:PORT` on the learner's host
//!   (`launch/local.sh --listen`) plays the remote actors there
//!   ([`protocol::transport::RemoteActorsLink`]): their transitions go into
//!   the replay server's queue as from local actors, header unchanged, and
//!   every parameter blob the learner publishes goes out to the actor hosts.
//! - `bridge actor-host --connect tcp/HOST:PORT` on each actor host
//!   (`launch/remote-actors.sh`) plays the replay server and the learner
//!   there ([`protocol::transport::ActorHostLink`]).
//!
//! # Keys
//!
//! | key | from → to | payload |
//! |---|---|---|
//! | `vima/hello` (query) | actor host → learner host | [`Hello`] as JSON; the reply is a [`Welcome`], or an error naming both sides' protocol versions and run ids |
//! | `vima/<run>/transitions` | actor host → learner host | [`TransitionHeader`] wire form, then the frame (and conditioning) bytes |
//! | `vima/<run>/params` | learner host → actor hosts | [`ParamsHeader`] wire form, then the blob |
//! | `vima/<run>/params/latest` (query) | actor host → learner host | the newest blob message, for a host that joins late |
//! | `vima/<run>/stats` (query) | actor host → learner host | a [`StatsBundle`]: the remote processes' stats files, written into the learner's run directory so that `summary.json` reconciles across hosts |
//!
//! A peer of another protocol version or run id is refused at the hello,
//! naming both; each transition also carries its sender's version, which
//! the replay server checks as for a local actor. Multicast and gossip
//! scouting are off: a bridge talks only to the endpoints it is given.
//!
//! # Losses
//!
//! Transitions travel reliably while the link is up (Zenoh over TCP, a
//! full queue blocks the sender, and the block reaches the actors as the
//! replay server's backpressure does). Those on the way when a link or a
//! bridge dies are lost: the replay server sees each as a sequence gap of
//! its actor, and `summary.json` counts them as `lost_in_bridge` (what the
//! remote actors delivered to their host's bridge less what the learner
//! host's bridge delivered to the replay server).

use protocol::actor_to_replay::TransitionHeader;
use protocol::learner_to_actor::ParamsHeader;
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The key every learner-host bridge answers hellos on (not per run, so
/// that a peer of another run id is told so instead of hearing nothing).
pub const HELLO_KEY: &str = "vima/hello";

/// `vima/<run_id>/<what>`.
pub fn key(run_id: &str, what: &str) -> String {
    format!("vima/{run_id}/{what}")
}

/// What an actor host says when it joins.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Hello {
    pub protocol_version: u32,
    pub run_id: String,
    /// The actor host's name (`--host`; its stats files are tagged with it).
    pub host: String,
}

/// The learner host's answer to a [`Hello`] it accepts.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Welcome {
    pub protocol_version: u32,
    pub run_id: String,
    pub host: String,
    /// The run's config file as the learner host's processes read it (the
    /// actor host runs its actors on this text).
    pub config_toml: String,
    /// Training actors on the learner host (ids `0 .. local_actors`): the
    /// first id free for remote actors.
    pub local_actors: usize,
    /// `run.actors`: remote actor ids must stay below it.
    pub run_actors: usize,
}

/// Why a peer is refused: another protocol version or another run id,
/// naming both sides' values (`None`: the peer matches).
pub fn refusal(
    ours_version: u32,
    ours_run: &str,
    theirs_version: u32,
    theirs_run: &str,
) -> Option<String> {
    let mut why = Vec::new();
    if ours_version != theirs_version {
        why.push(format!(
            "protocol version {theirs_version} against this side's {ours_version} \
             (build every host's binaries from one commit)"
        ));
    }
    if ours_run != theirs_run {
        why.push(format!(
            "run id `{theirs_run}` against this side's `{ours_run}`"
        ));
    }
    (!why.is_empty()).then(|| why.join("; "))
}

/// The remote processes' stats files, by file name.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct StatsBundle {
    pub host: String,
    pub files: BTreeMap<String, serde_json::Value>,
}

/// Whether a file of a [`StatsBundle`] may be written into the learner
/// host's run directory: an actor's `actor-K.rR.stats.json` or the actor
/// host bridge's `bridge-actor-host.rR.stats.json` (no path, nothing else).
pub fn forwarded_stats_name(name: &str) -> bool {
    let Some(stem) = name.strip_suffix(".stats.json") else {
        return false;
    };
    let Some((role, r)) = stem.rsplit_once(".r") else {
        return false;
    };
    let id_ok = match role.strip_prefix("actor-") {
        Some(k) => !k.is_empty() && k.bytes().all(|b| b.is_ascii_digit()),
        None => role == "bridge-actor-host",
    };
    id_ok && !r.is_empty() && r.bytes().all(|b| b.is_ascii_digit())
}

/// A transition as it crosses hosts: the header's wire form, then the
/// payload.
pub fn encode_transition(header: &TransitionHeader, payload: &[u8], out: &mut Vec<u8>) {
    out.clear();
    out.reserve(TransitionHeader::WIRE_BYTES + payload.len());
    header.write_wire(out);
    out.extend_from_slice(payload);
}

/// The header and payload of an [`encode_transition`] message; `None` when
/// it is too short or its payload is not the length its header announces.
pub fn decode_transition(bytes: &[u8]) -> Option<(TransitionHeader, &[u8])> {
    let (h, payload) = TransitionHeader::read_wire(bytes)?;
    (payload.len() == h.payload_bytes()).then_some((h, payload))
}

/// A parameter blob as it crosses hosts: the header's wire form, then the
/// blob.
pub fn encode_params(header: &ParamsHeader, blob: &[u8]) -> Vec<u8> {
    let mut out = Vec::with_capacity(ParamsHeader::WIRE_BYTES + blob.len());
    header.write_wire(&mut out);
    out.extend_from_slice(blob);
    out
}

/// The header and blob of an [`encode_params`] message; `None` when the
/// blob is not `blob_len` long.
pub fn decode_params(bytes: &[u8]) -> Option<(ParamsHeader, &[u8])> {
    let (h, blob) = ParamsHeader::read_wire(bytes)?;
    (blob.len() as u64 == h.blob_len).then_some((h, blob))
}

/// Follows each remote actor's stream (a new incarnation starts a new
/// one): counts the transitions missing from it, as the replay server
/// does, and tells a transition that arrives after a later one of its
/// stream. That happens when a killed actor-host bridge's last messages
/// are still being delivered while its successor's first ones arrive (two
/// Zenoh sessions feed one queue): forwarded, such a transition would go
/// back in the replay server's stream and count its gap twice.
#[derive(Debug, Default)]
pub struct GapCounter {
    last: BTreeMap<u32, (u64, u64)>,
    pub gaps: u64,
    pub out_of_order: u64,
}

impl GapCounter {
    /// Records `h`; `false` when it is older than a transition of its
    /// stream already seen (the caller drops it).
    pub fn see(&mut self, h: &TransitionHeader) -> bool {
        match self.last.get_mut(&h.actor_id) {
            Some((inc, seq)) if *inc == h.incarnation => {
                if h.sequence <= *seq {
                    self.out_of_order += 1;
                    return false;
                }
                self.gaps += h.sequence - (*seq + 1);
                *seq = h.sequence;
            }
            _ => {
                self.last.insert(h.actor_id, (h.incarnation, h.sequence));
            }
        }
        true
    }
}

/// A child process (a bridge a bench or a test started) stopped when
/// dropped: SIGTERM, so that it removes its shared memory, then SIGKILL
/// after 5 s.
pub struct ChildGuard(pub std::process::Child);

impl Drop for ChildGuard {
    fn drop(&mut self) {
        let _ = std::process::Command::new("kill")
            .arg(self.0.id().to_string())
            .status();
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(5);
        while std::time::Instant::now() < deadline {
            if let Ok(Some(_)) = self.0.try_wait() {
                return;
            }
            std::thread::sleep(std::time::Duration::from_millis(20));
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Writes `value` as JSON to `path` through `path.tmp` and a rename (a
/// reader never sees half a file).
pub fn write_json(path: &Path, value: &serde_json::Value) -> std::io::Result<()> {
    let mut tmp = path.as_os_str().to_owned();
    tmp.push(".tmp");
    std::fs::write(&tmp, serde_json::to_vec_pretty(value)?)?;
    std::fs::rename(&tmp, path)
}

/// A Zenoh peer configuration that listens on or connects to the given
/// endpoints only: multicast and gossip scouting off, so the session
/// reaches no one else. An endpoint is `tcp/ADDR:PORT`.
pub fn zenoh_config(listen: &[String], connect: &[String]) -> anyhow::Result<zenoh::Config> {
    use anyhow::Context;
    for e in listen.iter().chain(connect) {
        anyhow::ensure!(
            e.starts_with("tcp/")
                && e[4..]
                    .rsplit_once(':')
                    .is_some_and(|(_, p)| p.parse::<u16>().is_ok()),
            "endpoint `{e}` is not tcp/ADDR:PORT (the only transport this build has)"
        );
    }
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| format!("zenoh config `{k}` = {v}"))
    };
    set(&mut c, "mode", "\"peer\"".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    set(&mut c, "listen/endpoints", serde_json::to_string(listen)?)?;
    set(&mut c, "connect/endpoints", serde_json::to_string(connect)?)?;
    // No admin space, no timestamps: nothing here uses them.
    set(&mut c, "adminspace/enabled", "false".into())?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_peer_of_another_version_or_run_is_refused_naming_both() {
        assert_eq!(refusal(3, "a", 3, "a"), None);
        let v = refusal(3, "a", 2, "a").unwrap();
        assert!(v.contains("protocol version 2") && v.contains("3"), "{v}");
        let r = refusal(3, "run-a", 3, "run-b").unwrap();
        assert!(r.contains("`run-b`") && r.contains("`run-a`"), "{r}");
        let both = refusal(3, "x", 4, "y").unwrap();
        assert!(both.contains("version 4") && both.contains("`y`"), "{both}");
    }

    #[test]
    fn only_stats_files_of_actors_and_the_host_bridge_are_forwarded() {
        for ok in [
            "actor-3.r0.stats.json",
            "actor-12.r4.stats.json",
            "bridge-actor-host.r1.stats.json",
        ] {
            assert!(forwarded_stats_name(ok), "{ok}");
        }
        for bad in [
            "../actor-3.r0.stats.json",
            "actor-3/../x.r0.stats.json",
            "replay.stats.json",
            "learner.stats.json",
            "actor-.r0.stats.json",
            "actor-3.r.stats.json",
            "actor-3.r0.json",
            "eval.r0.stats.json",
        ] {
            assert!(!forwarded_stats_name(bad), "{bad}");
        }
    }

    #[test]
    fn transitions_and_params_round_trip_and_a_short_payload_is_refused() {
        let h = TransitionHeader {
            actor_id: 2,
            sequence: 5,
            frame_width: 2,
            frame_height: 2,
            frame_channels: 3,
            ..TransitionHeader::default()
        };
        let frame: Vec<u8> = (0..12).collect();
        let mut msg = Vec::new();
        encode_transition(&h, &frame, &mut msg);
        let (back, payload) = decode_transition(&msg).unwrap();
        assert_eq!((back.actor_id, back.sequence), (2, 5));
        assert_eq!(payload, &frame[..]);
        assert!(decode_transition(&msg[..msg.len() - 1]).is_none());

        let p = ParamsHeader {
            param_version: 9,
            blob_len: 3,
            ..ParamsHeader::default()
        };
        let m = encode_params(&p, &[7, 8, 9]);
        let (back, blob) = decode_params(&m).unwrap();
        assert_eq!(back.param_version, 9);
        assert_eq!(blob, &[7, 8, 9]);
        assert!(decode_params(&m[..m.len() - 1]).is_none());
    }

    #[test]
    fn gaps_are_counted_per_actor_and_a_new_incarnation_starts_afresh() {
        let t = |actor_id, incarnation, sequence| TransitionHeader {
            actor_id,
            incarnation,
            sequence,
            ..TransitionHeader::default()
        };
        let mut g = GapCounter::default();
        for h in [t(0, 1, 0), t(1, 1, 0), t(0, 1, 1), t(0, 1, 4), t(1, 1, 1)] {
            assert!(g.see(&h));
        }
        assert_eq!(g.gaps, 2, "actor 0 missed 2 and 3");
        // 3 arrives after 4 (a dead bridge's last message): refused, and
        // neither it nor 5 counts as a gap again.
        assert!(!g.see(&t(0, 1, 3)));
        assert!(g.see(&t(0, 1, 5)));
        assert_eq!((g.gaps, g.out_of_order), (2, 1));
        assert!(g.see(&t(0, 2, 10)));
        assert!(g.see(&t(0, 2, 11)));
        assert_eq!(g.gaps, 2, "a restarted actor's first sequence is no gap");
    }

    #[test]
    fn endpoints_other_than_tcp_addr_port_are_refused_naming_them() {
        assert!(zenoh_config(&["tcp/127.0.0.1:7447".into()], &[]).is_ok());
        let e = zenoh_config(&[], &["udp/127.0.0.1:7447".into()]).unwrap_err();
        assert!(format!("{e:#}").contains("udp/127.0.0.1:7447"), "{e:#}");
        let e = zenoh_config(&["tcp/127.0.0.1".into()], &[]).unwrap_err();
        assert!(format!("{e:#}").contains("tcp/ADDR:PORT"), "{e:#}");
    }
}
