//! N-step assembly, eviction, priorities and importance weights on
//! hand-built sequences.

use super::*;
use protocol::replay_to_learner::BatchView;
use rand::SeedableRng;

const SIDE: u32 = 4;
const FB: usize = (SIDE * SIDE * 3) as usize;

fn cfg(capacity: usize, n_step: usize, codec: FrameCodec) -> TableConfig {
    TableConfig {
        capacity,
        n_step,
        priority_exponent: 1.0,
        importance_exponent: 0.5,
        codec,
        frame_width: SIDE,
        frame_height: SIDE,
        frame_channels: 3,
        frame_stack: 1,
        arena_bytes: 0,
        condition_len: 0,
    }
}

/// Frame of `actor`'s step `t` of episode `ep`: first byte actor, second
/// episode, third step (and a smooth rest).
fn frame(actor: u32, ep: u64, t: u32) -> Vec<u8> {
    let mut f = vec![0u8; FB];
    f[0] = actor as u8;
    f[1] = ep as u8;
    f[2] = t as u8;
    for (i, b) in f.iter_mut().enumerate().skip(3) {
        *b = (i / 7) as u8;
    }
    f
}

#[derive(Clone)]
struct Actor {
    id: u32,
    seq: Sequencer,
}

impl Actor {
    fn new(id: u32) -> Self {
        Self {
            id,
            seq: Sequencer::new(id, 1000 + u64::from(id)),
        }
    }
    /// Message for step `t` of episode `ep`: reward r_{t-1} = t, discount
    /// as given.
    fn header(&mut self, ep: u64, t: u32, extra_flags: u32, discount: f32) -> TransitionHeader {
        let mut h = TransitionHeader {
            episode_id: ep,
            step: t,
            flags: extra_flags | if t == 0 { flags::FIRST } else { 0 },
            action: [t as f32; ACTION_CAPACITY],
            action_dim: 9,
            sparse_reward: t as f32,
            dense_reward: 10.0 * t as f32,
            discount,
            d_score: 0.01 * t as f32,
            frame_width: SIDE,
            frame_height: SIDE,
            frame_channels: 3,
            ..Default::default()
        };
        self.seq.stamp(&mut h);
        h
    }
    /// Inserts an episode of `len` steps (len + 1 messages) ending with
    /// `last_flags` and the given final discount.
    fn episode(
        &mut self,
        t: &mut ReplayTable,
        ep: u64,
        len: u32,
        last_flags: u32,
        last_discount: f32,
    ) {
        for step in 0..=len {
            let last = step == len;
            let h = self.header(
                ep,
                step,
                if last { flags::LAST | last_flags } else { 0 },
                if last { last_discount } else { 1.0 },
            );
            assert!(matches!(
                t.insert(&h, &frame(self.id, ep, step)),
                InsertOutcome::Stored { .. }
            ));
        }
    }
}

fn sample(t: &mut ReplayTable, batch: usize, seed: u64) -> (BatchHeader, AlignedBuffer) {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut buf = AlignedBuffer::default();
    let h = t.sample_batch(&mut rng, batch, 0, &mut buf).unwrap();
    (h, buf)
}

/// Checks every item of a batch against the hand-built episode data and
/// returns (actor, episode, start step, steps) per item.
fn check_items(
    view: &BatchView<'_>,
    episode_len: &dyn Fn(u32, u64) -> u32,
) -> Vec<(u32, u64, u32, u32)> {
    let n = view.header.n_step as usize;
    let mut out = Vec::new();
    for b in 0..view.header.batch_size as usize {
        let s0 = view.frame(b, 0);
        let (actor, ep, t0) = (u32::from(s0[0]), u64::from(s0[1]), u32::from(s0[2]));
        let len = episode_len(actor, ep);
        let k = view.steps[b];
        let expected_k = (len - t0).min(n as u32);
        assert_eq!(
            k, expected_k,
            "item at step {t0} of an episode of {len} has {k} steps"
        );
        assert_eq!(
            view.actions[b * 9],
            (t0 + 1) as f32,
            "a_t is the action of message t+1"
        );
        for j in 0..n {
            let r = b * n + j;
            if (j as u32) < k {
                let tj = t0 + 1 + j as u32;
                assert_eq!(view.sparse_rewards[r], tj as f32);
                assert_eq!(view.dense_rewards[r], 10.0 * tj as f32);
                assert!((view.d_scores[r] - 0.01 * tj as f32).abs() < 1e-6);
                assert_eq!(
                    view.frame(b, j + 1),
                    frame(actor, ep, tj).as_slice(),
                    "s_(t+{})",
                    j + 1
                );
            } else {
                assert_eq!(view.sparse_rewards[r], 0.0);
                assert_eq!(view.discounts[r], 0.0);
                assert!(
                    view.frame(b, j + 1).iter().all(|&p| p == 0),
                    "padding frames are zero"
                );
            }
        }
        out.push((actor, ep, t0, k));
    }
    out
}

#[test]
fn n_step_items_inside_and_at_the_end_of_an_episode() {
    for codec in [FrameCodec::Lz4, FrameCodec::None] {
        let mut t = ReplayTable::new(cfg(100, 3, codec)).unwrap();
        let mut a = Actor::new(1);
        a.episode(&mut t, 0, 7, flags::TRUNCATED, 1.0);
        // one item per step with a successor: t = 0..6
        assert_eq!(t.items(), 7);
        assert_eq!(t.counters().items_inserted, 7);
        assert_eq!(t.frames(), 8, "each frame stored once");
        let (h, buf) = sample(&mut t, 64, 1);
        let v = BatchView::new(&h, buf.as_bytes()).unwrap();
        let items = check_items(&v, &|_, _| 7);
        let mut starts: Vec<u32> = items.iter().map(|i| i.2).collect();
        starts.sort();
        starts.dedup();
        assert_eq!(
            starts,
            (0..7).collect::<Vec<_>>(),
            "every item is drawn from 64 samples"
        );
        // truncation bootstraps: discount 1 all the way, flags say why it ended
        for (b, item) in items.iter().enumerate() {
            let (t0, k) = (item.2, item.3 as usize);
            assert!(v.discounts[b * 3..b * 3 + k].iter().all(|&d| d == 1.0));
            let ends = t0 as usize + k == 7;
            assert_eq!(v.last_flags[b] & flags::LAST != 0, ends);
            assert_eq!(v.last_flags[b] & flags::TRUNCATED != 0, ends);
        }
    }
}

#[test]
fn items_become_sampleable_only_when_complete() {
    let mut t = ReplayTable::new(cfg(100, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    for step in 0..3 {
        let h = a.header(0, step, 0, 1.0);
        t.insert(&h, &frame(0, 0, step));
        assert_eq!(t.items(), 0, "after s_{step} no item has 3 steps yet");
    }
    let h = a.header(0, 3, 0, 1.0);
    assert_eq!(
        t.insert(&h, &frame(0, 0, 3)),
        InsertOutcome::Stored { items: 1 }
    );
    // the episode ends early: the pending items complete with fewer steps
    // (sent with discount 0, as the actor sends it: early termination is
    // terminal, see protocol::actor_to_replay)
    let h = a.header(0, 4, flags::LAST | flags::EARLY_TERMINATION, 0.0);
    assert_eq!(
        t.insert(&h, &frame(0, 0, 4)),
        InsertOutcome::Stored { items: 3 }
    );
    assert_eq!(t.items(), 4);
    let (h, buf) = sample(&mut t, 32, 2);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let items = check_items(&v, &|_, _| 4);
    for (b, item) in items.iter().enumerate() {
        if item.2 + item.3 == 4 {
            assert_ne!(v.last_flags[b] & flags::EARLY_TERMINATION, 0);
            // the table keeps the discount as sent: no bootstrap
            assert_eq!(v.discounts[b * 3 + item.3 as usize - 1], 0.0);
        }
    }
}

#[test]
fn terminal_zeroes_the_bootstrap_discount() {
    let mut t = ReplayTable::new(cfg(100, 5, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(2);
    a.episode(&mut t, 3, 3, flags::TERMINAL, 0.0);
    let (h, buf) = sample(&mut t, 16, 3);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let items = check_items(&v, &|_, _| 3);
    for (b, &(_, _, t0, k)) in items.iter().enumerate() {
        assert_eq!(
            t0 + k,
            3,
            "every item of a 3-step episode reaches its end with N = 5"
        );
        let d = &v.discounts[b * 5..b * 5 + k as usize];
        assert_eq!(*d.last().unwrap(), 0.0, "terminal step has discount 0");
        assert!(d[..d.len() - 1].iter().all(|&x| x == 1.0));
        assert_ne!(v.last_flags[b] & flags::TERMINAL, 0);
    }
}

#[test]
fn interleaved_actors_keep_their_own_chains() {
    let mut t = ReplayTable::new(cfg(1000, 3, FrameCodec::Lz4)).unwrap();
    let mut actors = [Actor::new(0), Actor::new(1), Actor::new(2)];
    let len = [9u32, 5, 12];
    for step in 0..=12u32 {
        for (k, a) in actors.iter_mut().enumerate() {
            if step <= len[k] {
                let last = step == len[k];
                let h = a.header(
                    7,
                    step,
                    if last {
                        flags::LAST | flags::TRUNCATED
                    } else {
                        0
                    },
                    1.0,
                );
                t.insert(&h, &frame(a.id, 7, step));
            }
        }
    }
    assert_eq!(t.items(), (9 + 5 + 12) as usize);
    let (h, buf) = sample(&mut t, 128, 4);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let items = check_items(&v, &|actor, _| len[actor as usize]);
    for actor in 0..3u32 {
        assert!(items.iter().any(|i| i.0 == actor));
    }
}

/// Frame of step `t` (of actor 0's episode 0) as [`frame`] marks it, the
/// rest noise drawn from `t` (LZ4 cannot shrink it).
fn noisy_frame(t: u32) -> Vec<u8> {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(u64::from(t));
    let mut f: Vec<u8> = (0..FB).map(|_| rand::Rng::random::<u8>(&mut rng)).collect();
    f[0] = 0;
    f[1] = 0;
    f[2] = t as u8;
    f
}

/// Checks every item of a batch of [`noisy_frame`]s of one endless
/// episode: 3 steps, each frame the one inserted. Returns the items' start
/// steps.
fn check_noisy(view: &BatchView<'_>) -> Vec<u32> {
    let make = noisy_frame;
    (0..view.header.batch_size as usize)
        .map(|b| {
            let t0 = u32::from(view.frame(b, 0)[2]);
            assert_eq!(view.frame(b, 0), make(t0).as_slice(), "s_t of step {t0}");
            assert_eq!(view.steps[b], 3);
            for j in 0..3 {
                let tj = t0 + 1 + j as u32;
                assert_eq!(view.frame(b, j + 1), make(tj).as_slice(), "s_(t+{})", j + 1);
            }
            t0
        })
        .collect()
}

/// Inserts steps `steps` of episode `ep` of actor `a` (no episode end).
fn insert_steps(
    t: &mut ReplayTable,
    a: &mut Actor,
    ep: u64,
    steps: std::ops::Range<u32>,
    make: &mut dyn FnMut(u32) -> Vec<u8>,
) {
    for step in steps {
        let h = a.header(ep, step, 0, 1.0);
        assert!(matches!(
            t.insert(&h, &make(step)),
            InsertOutcome::Stored { .. }
        ));
    }
}

/// A frame arena smaller than `capacity` frames evicts the oldest frames
/// early: the table holds what fits, the newest, with items that are
/// still exactly what was inserted, consistent counters, and an arena that
/// never grows. A snapshot of it restores the same batches.
#[test]
fn a_full_arena_evicts_the_oldest_frames_first() {
    let noisy_len = lz4_flex::block::compress(&noisy_frame(0)).len();
    let arena_bytes = (12 * noisy_len).max(2 * lz4_flex::block::get_maximum_output_size(FB));
    let fits = arena_bytes / noisy_len;
    let mut c = cfg(100, 3, FrameCodec::Lz4);
    c.arena_bytes = arena_bytes;
    let mut t = ReplayTable::new(c.clone()).unwrap();
    let mut a = Actor::new(0);
    insert_steps(&mut t, &mut a, 0, 0..60, &mut noisy_frame);
    let frames = t.frames() as usize;
    assert!(
        frames <= fits && frames + 2 >= fits,
        "{frames} frames held, about {fits} fit"
    );
    let counters = t.counters();
    assert_eq!(counters.frames_evicted, 60 - frames as u64);
    assert_eq!(
        counters.frames_evicted_for_bytes, counters.frames_evicted,
        "the slot ring (100) never wrapped: every eviction was for bytes"
    );
    assert!(t.frame_bytes_stored() as usize <= arena_bytes);
    assert_eq!(t.arena_bytes(), arena_bytes);
    assert!(t.arena.capacity() >= arena_bytes && t.arena.len() <= arena_bytes);
    // Items of the frames held: the newest steps, complete ones only.
    assert_eq!(t.items(), frames - 3);
    assert_eq!(
        counters.items_inserted,
        counters.items_evicted + t.items() as u64
    );
    let (h, buf) = sample(&mut t, 64, 1);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let starts = check_noisy(&v);
    let oldest = 60 - frames as u32;
    assert!(starts.iter().all(|&t0| t0 >= oldest), "{starts:?}");

    let mut bytes = Vec::new();
    t.write_snapshot(&mut bytes).unwrap();
    let mut r = ReplayTable::read_snapshot(c, bytes.as_slice()).unwrap();
    assert_eq!(r.counters(), t.counters());
    assert_eq!((r.frames(), r.items()), (t.frames(), t.items()));
    assert_eq!(r.arena_bytes(), arena_bytes);
    for seed in 0..3 {
        let (ht, bt) = sample(&mut t, 16, seed);
        let (hr, br) = sample(&mut r, 16, seed);
        assert_eq!(ht, hr);
        assert_eq!(bt.as_bytes(), br.as_bytes(), "batch of seed {seed}");
    }
    // The restored table goes on evicting oldest first.
    insert_steps(&mut r, &mut a, 0, 60..90, &mut noisy_frame);
    let (h, buf) = sample(&mut r, 64, 2);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let oldest = 90 - r.frames() as u32;
    let starts = check_noisy(&v);
    assert!(starts.iter().all(|&t0| t0 >= oldest), "{starts:?}");
    assert_eq!(r.arena_bytes(), arena_bytes);
}

/// With `arena_bytes = 0` the arena is sized once, from the first
/// `capacity` frames here (fewer than CALIBRATION_FRAMES), and then never
/// reallocates: frames that compress better need no new memory, frames
/// that compress worse are held as far as the arena goes.
#[test]
fn the_arena_is_sized_once_from_the_first_frames() {
    let capacity = 20;
    let mut t = ReplayTable::new(cfg(capacity, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    // Marked as `frame` marks them, the rest zero: a few bytes in LZ4.
    let flat = |step: u32| {
        let mut f = vec![0u8; FB];
        f[2] = step as u8;
        f
    };
    insert_steps(&mut t, &mut a, 0, 0..capacity as u32 - 1, &mut |s| flat(s));
    assert_eq!(
        t.arena_bytes(),
        0,
        "sized only once `capacity` frames arrived"
    );
    insert_steps(
        &mut t,
        &mut a,
        0,
        capacity as u32 - 1..capacity as u32,
        &mut |s| flat(s),
    );
    let sized = t.arena_bytes();
    let mean = t.frame_bytes_stored() as f64 / capacity as f64;
    assert!(
        sized as f64 >= ARENA_SLACK * mean * capacity as f64,
        "{sized} for {mean}"
    );
    let (arena_ptr, arena_cap) = (t.arena.as_ptr(), t.arena.capacity());

    // The same kind of frames: all `capacity` held, nothing evicted early.
    insert_steps(&mut t, &mut a, 0, 20..120, &mut |s| flat(s));
    assert_eq!(t.frames(), capacity as u64);
    assert_eq!(t.counters().frames_evicted_for_bytes, 0);
    // Noise: several times larger, so the arena holds fewer frames.
    insert_steps(&mut t, &mut a, 0, 120..220, &mut noisy_frame);
    assert!(t.frames() < capacity as u64, "{} frames", t.frames());
    assert!(t.counters().frames_evicted_for_bytes > 0);
    assert!(t.frame_bytes_stored() as usize <= sized);
    let (h, buf) = sample(&mut t, 32, 4);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    assert!(check_noisy(&v).iter().all(|&t0| t0 >= 120));
    assert_eq!(
        (t.arena.as_ptr(), t.arena.capacity()),
        (arena_ptr, arena_cap)
    );
    assert_eq!(t.arena_bytes(), sized);
}

/// A `frame_store_mb` too small for two frames is refused, naming the key.
#[test]
fn an_arena_too_small_for_two_frames_is_refused() {
    let mut c = cfg(10, 3, FrameCodec::Lz4);
    c.arena_bytes = FB;
    match ReplayTable::new(c) {
        Err(TableError::Invalid { field, .. }) => assert_eq!(field, "replay.frame_store_mb"),
        other => panic!("expected an error, got {:?}", other.err()),
    }
}

#[test]
fn eviction_removes_items_and_keeps_the_rest_consistent() {
    let capacity = 10;
    let mut t = ReplayTable::new(cfg(capacity, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    a.episode(&mut t, 0, 30, flags::TRUNCATED, 1.0);
    assert_eq!(t.frames(), capacity as u64);
    assert_eq!(t.counters().frames_evicted, 31 - capacity as u64);
    // the ring holds steps 21..=30; items start at 21..=29
    assert_eq!(t.items(), 9);
    let (h, buf) = sample(&mut t, 64, 5);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let items = check_items(&v, &|_, _| 30);
    assert!(
        items.iter().all(|i| i.2 >= 21),
        "no item of an evicted start survives"
    );
    // a key of an evicted item is stale
    assert!(!t.update_priority(0, 5.0));
    assert!(t.update_priority(v.keys[0], 5.0));
    let c = t.counters();
    assert_eq!(c.priority_updates_stale, 1);
    assert_eq!(c.items_inserted, c.items_evicted + t.items() as u64);
}

#[test]
fn a_slow_episode_on_a_small_table_abandons_items_whose_start_is_gone() {
    // actor 1 is slow: its start frames are evicted by actor 0's flood
    let mut t = ReplayTable::new(cfg(6, 3, FrameCodec::Lz4)).unwrap();
    let mut slow = Actor::new(1);
    let mut fast = Actor::new(0);
    let h = slow.header(0, 0, 0, 1.0);
    t.insert(&h, &frame(1, 0, 0));
    fast.episode(&mut t, 0, 8, flags::TRUNCATED, 1.0);
    let h = slow.header(0, 1, 0, 1.0);
    t.insert(&h, &frame(1, 0, 1));
    let c = t.counters();
    assert!(c.items_abandoned >= 1, "{c:?}");
    let (h, buf) = sample(&mut t, 32, 6);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    check_items(&v, &|actor, _| if actor == 0 { 8 } else { 100 });
}

#[test]
fn a_sequence_gap_breaks_the_chain_and_is_counted() {
    let mut t = ReplayTable::new(cfg(100, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    for step in 0..=3 {
        let h = a.header(0, step, 0, 1.0);
        t.insert(&h, &frame(0, 0, step));
    }
    let _lost = a.header(0, 4, 0, 1.0); // never arrives
    for step in 5..=9 {
        let last = step == 9;
        let h = a.header(
            0,
            step,
            if last {
                flags::LAST | flags::TRUNCATED
            } else {
                0
            },
            1.0,
        );
        t.insert(&h, &frame(0, 0, step));
    }
    let c = t.counters();
    assert_eq!(c.lost_in_transit, 1);
    assert_eq!(c.items_abandoned, 3, "items at 1, 2, 3 can never complete");
    // items: 0 (complete before the gap) and 5..=8 after it
    assert_eq!(t.items(), 5);
    let (h, buf) = sample(&mut t, 64, 7);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    for b in 0..64 {
        let t0 = u32::from(v.frame(b, 0)[2]);
        let k = v.steps[b];
        assert!(t0 + k <= 3 || t0 >= 5, "item {t0}+{k} spans the gap");
    }
}

#[test]
fn a_restarted_actor_starts_a_new_chain() {
    let mut t = ReplayTable::new(cfg(100, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(4);
    for step in 0..=2 {
        let h = a.header(0, step, 0, 1.0);
        t.insert(&h, &frame(4, 0, step));
    }
    // killed; the restart has a new incarnation and starts at sequence 0
    let mut b = Actor {
        id: 4,
        seq: Sequencer::new(4, 99),
    };
    b.episode(&mut t, 0, 4, flags::TRUNCATED, 1.0);
    let c = t.counters();
    assert_eq!(c.actor_incarnations, 2);
    assert_eq!(c.items_abandoned, 3);
    assert_eq!(c.lost_in_transit, 0);
    assert_eq!(t.items(), 4);
}

#[test]
fn bad_messages_are_dropped_with_a_reason() {
    let mut t = ReplayTable::new(cfg(100, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    let mut h = a.header(0, 0, 0, 1.0);
    h.protocol_version = PROTOCOL_VERSION + 1;
    assert_eq!(
        t.insert(&h, &frame(0, 0, 0)),
        InsertOutcome::Dropped(DropReason::Protocol)
    );
    let h = a.header(0, 0, 0, 1.0);
    assert_eq!(
        t.insert(&h, &[0; 5]),
        InsertOutcome::Dropped(DropReason::Malformed)
    );
    let h = a.header(0, 0, flags::EVALUATION, 1.0);
    assert_eq!(
        t.insert(&h, &frame(0, 0, 0)),
        InsertOutcome::Dropped(DropReason::Evaluation)
    );
    let c = t.counters();
    assert_eq!((c.received, c.stored), (3, 0));
    assert_eq!(
        c.dropped_protocol + c.dropped_malformed + c.dropped_evaluation,
        3
    );
}

#[test]
fn priorities_drive_sampling_and_importance_weights() {
    // two one-step episodes -> two items; priority_exponent 1, beta 0.5
    let mut t = ReplayTable::new(cfg(100, 1, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    a.episode(&mut t, 0, 1, flags::TRUNCATED, 1.0);
    a.episode(&mut t, 1, 1, flags::TRUNCATED, 1.0);
    assert_eq!(t.items(), 2);
    let (h, buf) = sample(&mut t, 2, 8);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let key_of = |ep: u64| {
        (0..2)
            .find(|&b| u64::from(v.frame(b, 0)[1]) == ep)
            .map(|b| v.keys[b])
    };
    let (k0, k1) = (key_of(0).unwrap(), key_of(1).unwrap());
    assert!(t.update_priority(k0, 1.0 - PRIORITY_EPSILON as f32));
    assert!(t.update_priority(k1, 4.0 - PRIORITY_EPSILON as f32));
    let (h, buf) = sample(&mut t, 4000, 9);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let n1 = v.keys.iter().filter(|&&k| k == k1).count() as f64;
    let share = n1 / 4000.0;
    assert!((share - 0.8).abs() < 0.02, "P(item 1) = 4/5, drew {share}");
    // w = (2 * P)^-0.5 normalised by the max (item 0's):
    // w0 = 1, w1 = (0.4 / 1.6)^0.5 = 0.5
    for b in 0..4000 {
        let expected = if v.keys[b] == k1 { 0.5 } else { 1.0 };
        assert!(
            (v.weights[b] - expected).abs() < 1e-4,
            "weight {} for key {}",
            v.weights[b],
            v.keys[b]
        );
    }
}

#[test]
fn new_items_enter_at_the_highest_priority_seen() {
    let mut t = ReplayTable::new(cfg(100, 1, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    a.episode(&mut t, 0, 1, flags::TRUNCATED, 1.0);
    let (h, buf) = sample(&mut t, 1, 10);
    let key = BatchView::new(&h, buf.as_bytes()).unwrap().keys[0];
    assert!(t.update_priority(key, 9.0));
    a.episode(&mut t, 1, 1, flags::TRUNCATED, 1.0);
    let (h, buf) = sample(&mut t, 2000, 11);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let share_new = v.keys.iter().filter(|&&k| k != key).count() as f64 / 2000.0;
    assert!(
        (share_new - 0.5).abs() < 0.03,
        "new item shares the max priority: {share_new}"
    );
}

#[test]
fn empty_table_is_an_error() {
    let mut t = ReplayTable::new(cfg(10, 3, FrameCodec::Lz4)).unwrap();
    let mut a = Actor::new(0);
    let h = a.header(0, 0, 0, 1.0);
    t.insert(&h, &frame(0, 0, 0));
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
    let mut buf = AlignedBuffer::default();
    assert_eq!(
        t.sample_batch(&mut rng, 4, 0, &mut buf).unwrap_err(),
        TableError::Empty
    );
}

#[test]
fn same_seed_same_batch() {
    let build = || {
        let mut t = ReplayTable::new(cfg(100, 3, FrameCodec::Lz4)).unwrap();
        let mut a = Actor::new(0);
        a.episode(&mut t, 0, 20, flags::TRUNCATED, 1.0);
        t
    };
    let (mut t1, mut t2) = (build(), build());
    t2.set_decode_threads(3);
    let (_, b1) = sample(&mut t1, 16, 42);
    let (_, b2) = sample(&mut t2, 16, 42);
    assert_eq!(
        b1.as_bytes(),
        b2.as_bytes(),
        "threads change nothing but speed"
    );
}

#[test]
fn state_observations_are_stored_with_their_own_length() {
    let c = protocol::Config::from_toml_str(
        "[env]\ntask = \"walker\"\nobservation = \"state\"\n[imitation]\nreward = \"dense\"\n[d4pg]\nn_step = 2\n",
        std::path::Path::new("w.toml"),
    )
    .unwrap();
    let tc = TableConfig::from_config(&c).unwrap();
    assert_eq!(tc.frame_bytes(), c.observation_len());
    assert_eq!(
        (tc.frame_width, tc.frame_height, tc.frame_channels),
        (96, 1, 1)
    );
    let mut t = ReplayTable::new(tc).unwrap();
    let mut seq = Sequencer::new(0, 7);
    let state = |step: u32| -> Vec<u8> {
        (0..c.observation_len())
            .map(|i| (i as u32 * 7 + step) as u8)
            .collect()
    };
    for step in 0..=3u32 {
        let mut h = TransitionHeader {
            episode_id: 0,
            step,
            flags: match step {
                0 => flags::FIRST,
                3 => flags::LAST | flags::TRUNCATED,
                _ => 0,
            },
            action_dim: 6,
            discount: 1.0,
            frame_width: 96,
            frame_height: 1,
            frame_channels: 1,
            ..Default::default()
        };
        seq.stamp(&mut h);
        assert!(matches!(
            t.insert(&h, &state(step)),
            InsertOutcome::Stored { .. }
        ));
    }
    // A frame-sized observation is refused as malformed.
    let mut h = TransitionHeader {
        episode_id: 1,
        flags: flags::FIRST,
        frame_width: 64,
        frame_height: 64,
        frame_channels: 3,
        ..Default::default()
    };
    seq.stamp(&mut h);
    assert_eq!(
        t.insert(&h, &vec![0; 64 * 64 * 3]),
        InsertOutcome::Dropped(DropReason::Malformed)
    );
    let (header, buf) = sample(&mut t, 4, 1);
    let view = BatchView::new(&header, buf.as_bytes()).unwrap();
    assert_eq!(view.layout.frame_bytes, c.observation_len());
    for b in 0..4 {
        let s0 = view.frame(b, 0);
        let step = u32::from(s0[0]);
        assert!(step < 3, "item starts before the last step");
        assert_eq!(s0, &state(step)[..]);
    }
}

fn stacked_cfg(capacity: usize, n_step: usize, k: usize) -> TableConfig {
    TableConfig {
        frame_stack: k,
        ..cfg(capacity, n_step, FrameCodec::Lz4)
    }
}

/// The `k` frames of a stacked frame (HWC, `3k` channels), oldest first.
fn unstack(stacked: &[u8], k: usize) -> Vec<Vec<u8>> {
    (0..k)
        .map(|f| {
            stacked
                .chunks_exact(3 * k)
                .flat_map(|px| px[3 * f..3 * f + 3].to_vec())
                .collect()
        })
        .collect()
}

/// Checks that frame `j` of every item of `view` is the stack of the
/// episode's frames `t0+j-k+1 .. t0+j`, the first frame standing in for
/// steps before 0, and returns (episode, start step) per item.
fn check_stacks(view: &BatchView<'_>, k: usize) -> Vec<(u64, u32)> {
    let mut out = Vec::new();
    for b in 0..view.header.batch_size as usize {
        let newest = unstack(view.frame(b, 0), k).pop().unwrap();
        let (actor, ep, t0) = (
            u32::from(newest[0]),
            u64::from(newest[1]),
            u32::from(newest[2]),
        );
        for j in 0..=view.steps[b] as usize {
            let tj = t0 as i64 + j as i64;
            for (f, got) in unstack(view.frame(b, j), k).iter().enumerate() {
                let want = (tj - (k - 1 - f) as i64).max(0) as u32;
                assert_eq!(
                    got,
                    &frame(actor, ep, want),
                    "episode {ep}, item at {t0}, frame {j}: stack entry {f} is step {want}"
                );
            }
        }
        out.push((ep, t0));
    }
    out
}

#[test]
fn frame_stacks_repeat_the_first_frame_and_never_cross_episodes() {
    let k = 3;
    let mut t = ReplayTable::new(stacked_cfg(100, 2, k)).unwrap();
    let mut a = Actor::new(4);
    a.episode(&mut t, 7, 6, flags::TRUNCATED, 1.0);
    a.episode(&mut t, 8, 5, 0, 0.0);
    // 6 + 5 items of equal priority: a batch of 11 draws each once.
    assert_eq!(t.items(), 11);
    let (h, buf) = sample(&mut t, 11, 3);
    assert_eq!(h.frame_channels, 9, "3 channels per stacked frame");
    assert_eq!(h.layout().frame_bytes, 3 * FB);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let mut items = check_stacks(&v, k);
    items.sort();
    let want: Vec<(u64, u32)> = (0..6)
        .map(|s| (7, s))
        .chain((0..5).map(|s| (8, s)))
        .collect();
    assert_eq!(items, want);
    // The first stack of episode 8 is its first frame three times (no frame
    // of episode 7), and the stack at step 4 is steps 2, 3, 4.
    let first = (0..11).find(|&b| v.frame(b, 0)[7..9] == [8, 0]).unwrap();
    assert_eq!(unstack(v.frame(first, 0), k), vec![frame(4, 8, 0); 3]);
    let at4 = (0..11).find(|&b| v.frame(b, 0)[7..9] == [8, 4]).unwrap();
    assert_eq!(
        unstack(v.frame(at4, 0), k),
        vec![frame(4, 8, 2), frame(4, 8, 3), frame(4, 8, 4)]
    );
    // Its last stack (s_{t+1}, the terminal frame 5) is steps 3, 4, 5;
    // padding after it is zero.
    assert_eq!(v.steps[at4], 1);
    assert_eq!(
        unstack(v.frame(at4, 1), k),
        vec![frame(4, 8, 3), frame(4, 8, 4), frame(4, 8, 5)]
    );
    assert!(v.frame(at4, 2).iter().all(|&p| p == 0));
}

#[test]
fn the_newest_channels_of_a_stack_are_the_unstacked_batch() {
    let build = |k: usize| {
        let mut t = ReplayTable::new(stacked_cfg(100, 3, k)).unwrap();
        let mut a = Actor::new(0);
        a.episode(&mut t, 0, 9, flags::TRUNCATED, 1.0);
        a.episode(&mut t, 1, 4, flags::TRUNCATED, 1.0);
        t
    };
    let (mut plain, mut stacked) = (build(1), build(4));
    let (hp, bp) = sample(&mut plain, 8, 11);
    let (hs, bs) = sample(&mut stacked, 8, 11);
    let (vp, vs) = (
        BatchView::new(&hp, bp.as_bytes()).unwrap(),
        BatchView::new(&hs, bs.as_bytes()).unwrap(),
    );
    assert_eq!(vp.keys, vs.keys);
    assert_eq!(vp.sparse_rewards, vs.sparse_rewards);
    for b in 0..8 {
        for j in 0..=vp.steps[b] as usize {
            assert_eq!(unstack(vs.frame(b, j), 4)[3], vp.frame(b, j));
        }
    }
    check_stacks(&vs, 4);
    // More decode threads, the same stacked bytes.
    let mut threaded = build(4);
    threaded.set_decode_threads(3);
    let (_, bt) = sample(&mut threaded, 8, 11);
    assert_eq!(bt.as_bytes(), bs.as_bytes());
}

#[test]
fn items_whose_stack_reaches_an_evicted_frame_are_evicted() {
    let capacity = 8;
    let k = 3;
    let mut t = ReplayTable::new(stacked_cfg(capacity, 1, k)).unwrap();
    let mut a = Actor::new(0);
    a.episode(&mut t, 0, 20, flags::TRUNCATED, 1.0);
    // The ring holds steps 13..=20; items start at 13..=19, but those at 13
    // and 14 would stack the evicted steps 11 and 12.
    assert_eq!(t.items(), 5);
    let (h, buf) = sample(&mut t, 32, 2);
    let v = BatchView::new(&h, buf.as_bytes()).unwrap();
    let items = check_stacks(&v, k);
    assert!(
        items.iter().all(|&(_, t0)| (15..=19).contains(&t0)),
        "{items:?}"
    );
    let c = t.counters();
    assert_eq!(c.items_inserted, c.items_evicted + t.items() as u64);
    // An episode longer than the ring whose pending item loses its history
    // before completing is abandoned, not served with a broken stack.
    let mut t = ReplayTable::new(stacked_cfg(4, 3, k)).unwrap();
    a.episode(&mut t, 1, 12, flags::TRUNCATED, 1.0);
    let (h, buf) = sample(&mut t, 16, 1);
    check_stacks(&BatchView::new(&h, buf.as_bytes()).unwrap(), k);
}

/// A table written to a snapshot and read back is the same table: equal
/// counters and frames, the same batch for the same seed, and an item
/// still waiting for its N-th step when the snapshot was taken completes
/// in both alike when that step arrives. Other settings and a cut-short
/// file are refused.
#[test]
fn a_snapshot_round_trip_restores_the_same_table() {
    for (codec, stack) in [(FrameCodec::Lz4, 1), (FrameCodec::None, 3)] {
        let mut c = cfg(40, 3, codec);
        c.frame_stack = stack;
        let mut t = ReplayTable::new(c.clone()).unwrap();
        let (mut a0, mut a1) = (Actor::new(0), Actor::new(1));
        // Wraps the ring (evictions), and leaves actor 1 mid-episode.
        for ep in 0..4 {
            a0.episode(&mut t, ep, 9, 0, 0.0);
        }
        for step in 0..5 {
            let h = a1.header(7, step, 0, 1.0);
            t.insert(&h, &frame(1, 7, step));
        }
        assert!(t.update_priority(t.next_generation - 20, 3.5));
        let mut bytes = Vec::new();
        t.write_snapshot(&mut bytes).unwrap();
        let mut r = ReplayTable::read_snapshot(c.clone(), bytes.as_slice()).unwrap();
        assert_eq!(r.counters(), t.counters());
        assert_eq!((r.items(), r.frames()), (t.items(), t.frames()));
        assert_eq!(r.frame_bytes_stored(), t.frame_bytes_stored());
        assert_eq!(r.tree.total(), t.tree.total());
        let mut a1_restored = a1.clone();
        for (table, actor) in [(&mut t, &mut a1), (&mut r, &mut a1_restored)] {
            let h = actor.header(7, 5, 0, 1.0);
            assert_eq!(
                table.insert(&h, &frame(1, 7, 5)),
                InsertOutcome::Stored { items: 1 },
                "the pending item of step 2 completes"
            );
        }
        // (The new frame also evicted the oldest slot's item, in both.)
        assert_eq!(r.items(), t.items());
        assert_eq!(r.counters(), t.counters());
        for seed in 0..3 {
            let (ht, bt) = sample(&mut t, 16, seed);
            let (hr, br) = sample(&mut r, 16, seed);
            assert_eq!(ht, hr);
            assert_eq!(bt.as_bytes(), br.as_bytes(), "batch of seed {seed}");
        }

        let mut other = c.clone();
        other.capacity = 41;
        match ReplayTable::read_snapshot(other, bytes.as_slice()) {
            Err(SnapshotError::Mismatch { field, .. }) => assert_eq!(field, "replay.capacity"),
            other => panic!("expected a capacity mismatch, got {:?}", other.err()),
        }
        let cut = &bytes[..bytes.len() - 10];
        assert!(ReplayTable::read_snapshot(c.clone(), cut).is_err());
        assert!(matches!(
            ReplayTable::read_snapshot(c, &b"not a snapshot at all"[..]),
            Err(SnapshotError::Magic(_))
        ));
    }
}

/// The payload of a conditioned message: the frame, then `[t, 100 + ep]`
/// as little-endian f32.
fn conditioned(actor: u32, ep: u64, t: u32) -> Vec<u8> {
    let mut p = frame(actor, ep, t);
    for v in [t as f32, 100.0 + ep as f32] {
        p.extend_from_slice(&v.to_le_bytes());
    }
    p
}

/// Conditioning vectors (`imitation.cpc_condition_k`): each stored step's
/// vector reaches the batch beside its frame, `s_t .. s_{t+k}` (zero after
/// `k`), with frame stacking too; a message without one, or of another
/// length, is dropped as malformed; a snapshot keeps them, and is refused
/// by a table without conditioning, naming the setting.
#[test]
fn conditioning_vectors_travel_with_their_frames() {
    let mut c = stacked_cfg(60, 3, 2);
    c.condition_len = 2;
    let mut t = ReplayTable::new(c.clone()).unwrap();
    let mut a = Actor::new(3);
    let len = 7;
    for ep in [5u64, 6] {
        for step in 0..=len {
            let last = step == len;
            let mut h = a.header(ep, step, if last { flags::LAST } else { 0 }, 1.0);
            h.condition_len = 2;
            assert!(matches!(
                t.insert(&h, &conditioned(3, ep, step)),
                InsertOutcome::Stored { .. }
            ));
        }
    }
    // A frame without its vector, and a header announcing another length.
    let mut h = a.header(9, 0, 0, 1.0);
    assert_eq!(
        t.insert(&h, &frame(3, 9, 0)),
        InsertOutcome::Dropped(DropReason::Malformed)
    );
    h = a.header(9, 0, 0, 1.0);
    h.condition_len = 3;
    assert_eq!(
        t.insert(&h, &conditioned(3, 9, 0)),
        InsertOutcome::Dropped(DropReason::Malformed)
    );

    let check = |t: &mut ReplayTable| {
        let (h, buf) = sample(t, 14, 1);
        assert_eq!(h.condition_len, 2);
        let v = BatchView::new(&h, buf.as_bytes()).unwrap();
        let n = 3;
        let mut seen = 0;
        for (b, (ep, t0)) in check_stacks(&v, 2).into_iter().enumerate() {
            for j in 0..=n {
                let got = &v.conditions[(b * (n + 1) + j) * 2..(b * (n + 1) + j + 1) * 2];
                if j <= v.steps[b] as usize {
                    assert_eq!(got, &[(t0 as usize + j) as f32, 100.0 + ep as f32]);
                    seen += 1;
                } else {
                    assert_eq!(got, &[0.0, 0.0], "padding after the item's steps");
                }
            }
        }
        assert!(seen > 14, "s_t and at least one next state per item");
        buf
    };
    let before = check(&mut t);
    let mut bytes = Vec::new();
    t.write_snapshot(&mut bytes).unwrap();
    let mut r = ReplayTable::read_snapshot(c.clone(), bytes.as_slice()).unwrap();
    assert_eq!(check(&mut r).as_bytes(), before.as_bytes());
    let mut plain = c;
    plain.condition_len = 0;
    match ReplayTable::read_snapshot(plain, bytes.as_slice()) {
        Err(SnapshotError::Mismatch { field, .. }) => {
            assert!(field.contains("cpc_condition_k"), "{field}")
        }
        other => panic!("expected a conditioning mismatch, got {:?}", other.err()),
    }
}
