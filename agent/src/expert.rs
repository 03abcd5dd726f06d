//! Sampling expert frames for the discriminators: any frame of any
//! demonstration for `D`, and frames from the last `1/M` of each
//! demonstration for `D_goal` (paper section 3.3).

use crate::AgentError;
use rand::Rng;

/// Demonstration frames (RGB u8, `[S, S, 3]` each), episode by episode.
pub struct ExpertFrames {
    frame_len: usize,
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
            episodes,
            cumulative,
        })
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

    /// Fills `out` (a whole number of frames) with frames drawn uniformly
    /// over all demonstration frames.
    pub fn sample<R: Rng + ?Sized>(&self, rng: &mut R, out: &mut [u8]) {
        assert_eq!(
            out.len() % self.frame_len,
            0,
            "sample: out is not a whole number of frames"
        );
        for dst in out.chunks_exact_mut(self.frame_len) {
            let i = rng.random_range(0..self.len());
            let e = self.cumulative.partition_point(|&c| c <= i);
            let start = if e == 0 { 0 } else { self.cumulative[e - 1] };
            dst.copy_from_slice(self.frame(e, i - start));
        }
    }

    /// Fills `out` with goal frames: a uniformly drawn episode, then a frame
    /// uniformly from its last `ceil(len / m)` frames.
    pub fn sample_goal<R: Rng + ?Sized>(&self, rng: &mut R, m: u32, out: &mut [u8]) {
        assert_eq!(
            out.len() % self.frame_len,
            0,
            "sample_goal: out is not a whole number of frames"
        );
        let m = m.max(1) as usize;
        for dst in out.chunks_exact_mut(self.frame_len) {
            let e = rng.random_range(0..self.episodes.len());
            let len = self.episodes[e].len() / self.frame_len;
            let tail = len.div_ceil(m);
            let i = rng.random_range(len - tail..len);
            dst.copy_from_slice(self.frame(e, i));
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
}
