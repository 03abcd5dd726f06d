//! Sampling expert frames for the discriminators: any frame of any
//! demonstration for `D`, and frames from the last `1/M` of each
//! demonstration for `D_goal` (paper section 3.3).
//!
//! With `env.frame_stack = k` ([`ExpertFrames::with_frame_stack`]) each
//! sampled observation is the drawn frame stacked with the `k - 1` before
//! it in the same demonstration, the demonstration's first frame standing
//! in before its start: the rule of the replay server's batches and of the
//! actor's [`crate::FrameStacker`]. The draws are the same as without
//! stacking (one per observation).

use crate::AgentError;
use crate::frame_stack::stack_frames;
use protocol::config::MAX_FRAME_STACK;
use rand::Rng;

/// Demonstration frames (RGB u8, `[S, S, 3]` each), episode by episode.
pub struct ExpertFrames {
    frame_len: usize,
    /// Frames per sampled observation.
    stack: usize,
    episodes: Vec<Vec<u8>>,
    /// Cumulative frame counts, for uniform sampling over all frames.
    cumulative: Vec<usize>,
}

impl ExpertFrames {
    /// Wraps episodes of `image_size` frames (`episodes[e].len()` a multiple
    /// of the frame size, none empty).
    pub fn new(image_size: u32, episodes: Vec<Vec<u8>>) -> Result<Self, AgentError> {
        let frame_len = image_size as usize * image_size as usize * 3;
        if episodes.is_empty() {
            return Err(AgentError::LengthMismatch {
                name: "expert episodes",
                expected: 1,
                got: 0,
            });
        }
        let mut cumulative = Vec::with_capacity(episodes.len());
        let mut total = 0;
        for e in &episodes {
            if e.is_empty() || e.len() % frame_len != 0 {
                return Err(AgentError::LengthMismatch {
                    name: "expert episode bytes (a positive multiple of the frame size)",
                    expected: frame_len,
                    got: e.len(),
                });
            }
            total += e.len() / frame_len;
            cumulative.push(total);
        }
        Ok(Self {
            frame_len,
            stack: 1,
            episodes,
            cumulative,
        })
    }

    /// Samples observations of `k` stacked frames (`[S, S, 3k]`, see the
    /// module docs) from now on; `k` in `1..=8`.
    pub fn with_frame_stack(mut self, k: usize) -> Result<Self, AgentError> {
        if !(1..=MAX_FRAME_STACK).contains(&k) {
            return Err(AgentError::Config {
                field: "env.frame_stack",
                value: k.to_string(),
                reason: "must be in 1..=8",
            });
        }
        self.stack = k;
        Ok(self)
    }

    /// Bytes of one sampled observation (`k` frames).
    pub fn observation_len(&self) -> usize {
        self.stack * self.frame_len
    }

    /// Total frames.
    pub fn len(&self) -> usize {
        *self.cumulative.last().unwrap_or(&0)
    }

    /// Whether there are no frames (never, once built).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of episodes.
    pub fn episodes(&self) -> usize {
        self.episodes.len()
    }

    fn frame(&self, episode: usize, index: usize) -> &[u8] {
        &self.episodes[episode][index * self.frame_len..(index + 1) * self.frame_len]
    }

    /// Writes the observation ending at frame `index` of `episode`.
    fn write_observation(&self, episode: usize, index: usize, out: &mut [u8]) {
        let k = self.stack;
        stack_frames(k, 3, out, |f| {
            self.frame(episode, (index + f + 1).saturating_sub(k))
        });
    }

    /// Fills `out` (a whole number of observations) with observations
    /// whose newest frame is drawn uniformly over all demonstration frames.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R, out: &mut [u8]) {
        assert_eq!(
            out.len() % self.observation_len(),
            0,
            "sample: out is not a whole number of observations"
        );
        for dst in out.chunks_exact_mut(self.observation_len()) {
            let i = rng.random_range(0..self.len());
            let e = self.cumulative.partition_point(|&c| c <= i);
            let start = if e == 0 { 0 } else { self.cumulative[e - 1] };
            self.write_observation(e, i - start, dst);
        }
    }

    /// Fills `out` with goal observations: a uniformly drawn episode, then
    /// a newest frame uniformly from its last `ceil(len / m)` frames.
    pub fn sample_goal<R: Rng + ?Sized>(&self, rng: &mut R, m: u32, out: &mut [u8]) {
        assert_eq!(
            out.len() % self.observation_len(),
            0,
            "sample_goal: out is not a whole number of observations"
        );
        let m = m.max(1) as usize;
        for dst in out.chunks_exact_mut(self.observation_len()) {
            let e = rng.random_range(0..self.episodes.len());
            let len = self.episodes[e].len() / self.frame_len;
            let tail = len.div_ceil(m);
            let i = rng.random_range(len - tail..len);
            self.write_observation(e, i, dst);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn goal_frames_come_from_the_last_third() {
        // 2x2 frames; each frame's bytes equal its index within the episode.
        let fl = 12;
        let ep = |n: usize| (0..n).flat_map(|i| vec![i as u8; fl]).collect::<Vec<u8>>();
        let frames = ExpertFrames::new(2, vec![ep(9), ep(30)]).unwrap();
        assert_eq!(frames.len(), 39);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut out = vec![0u8; 200 * fl];
        frames.sample_goal(&mut rng, 3, &mut out);
        for f in out.chunks_exact(fl) {
            // episode of 9: indices 6..9; of 30: 20..30
            assert!(
                (6..9).contains(&f[0]) || (20..30).contains(&f[0]),
                "{}",
                f[0]
            );
        }
        frames.sample(&mut rng, &mut out);
        let early = out.chunks_exact(fl).filter(|f| f[0] < 6).count();
        assert!(early > 0, "uniform sampling reaches the early frames");
        assert!(ExpertFrames::new(2, vec![vec![0; 5]]).is_err());
    }

    /// Stacks of 3: the drawn frame and the two before it in the same
    /// demonstration, its first frame repeated at the start; the draws
    /// (the newest frames) are those of unstacked sampling.
    #[test]
    fn expert_observations_stack_frames_of_one_demonstration() {
        let fl = 12;
        // Frame i of episode e: every byte 100 * e + i.
        let ep = |e: u8, n: u8| {
            (0..n)
                .flat_map(|i| vec![100 * e + i; fl])
                .collect::<Vec<u8>>()
        };
        let plain = ExpertFrames::new(2, vec![ep(0, 4), ep(1, 6)]).unwrap();
        let stacked = ExpertFrames::new(2, vec![ep(0, 4), ep(1, 6)])
            .unwrap()
            .with_frame_stack(3)
            .unwrap();
        assert_eq!(stacked.observation_len(), 3 * fl);
        let (mut r1, mut r2) = (
            rand_chacha::ChaCha8Rng::seed_from_u64(5),
            rand_chacha::ChaCha8Rng::seed_from_u64(5),
        );
        let mut one = vec![0u8; 300 * fl];
        let mut three = vec![0u8; 300 * 3 * fl];
        plain.sample(&mut r1, &mut one);
        stacked.sample(&mut r2, &mut three);
        let mut seen_first = false;
        for (newest, obs) in one.chunks_exact(fl).zip(three.chunks_exact(3 * fl)) {
            let (e, i) = (newest[0] / 100, newest[0] % 100);
            let want: Vec<u8> = [i.saturating_sub(2), i.saturating_sub(1), i]
                .iter()
                .map(|&j| 100 * e + j)
                .collect();
            // Every pixel (9 bytes) holds the three frames' RGB, oldest first.
            for px in obs.chunks_exact(9) {
                assert_eq!([px[0], px[3], px[6]], want[..], "episode {e}, frame {i}");
                assert!(px[..3].iter().all(|&v| v == px[0]));
            }
            seen_first |= i == 0;
        }
        assert!(seen_first, "the first frame of a demonstration was drawn");
        let mut goal = vec![0u8; 50 * 3 * fl];
        stacked.sample_goal(&mut r2, 2, &mut goal);
        for obs in goal.chunks_exact(3 * fl) {
            let (e, i) = (obs[6] / 100, obs[6] % 100);
            assert!(i >= if e == 0 { 2 } else { 3 }, "goal from the last half");
            assert_eq!([obs[0], obs[3]], [obs[6] - 2, obs[6] - 1]);
        }
        assert!(plain.with_frame_stack(9).is_err());
    }
}
