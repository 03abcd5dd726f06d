//! Frame stacking on the agent's side (`env.frame_stack = k`): the acting
//! observation of an actor, and expert observations for the discriminator.
//!
//! A stacked observation is the channel-concatenation of the last `k`
//! frames of one episode in the frames' own HWC layout: each pixel holds
//! the oldest frame's channels first and the newest frame's last
//! (`[S, S, 3k]` for RGB frames). Before the episode's `k`-th frame its
//! first frame stands in for the missing ones. The replay server builds the
//! observations of its batches by the same rule (`replay_server::table`),
//! so the actor, the learner's batches and the expert observations agree.

use crate::AgentError;
use crate::networks::ObsSpec;
use protocol::Config;

/// Writes `k` frames of pixels of `channels` bytes each (`frame(f)` is the
/// `f`-th, oldest first) as one frame of `k * channels` bytes per pixel
/// into `out`.
pub fn stack_frames<'a>(
    k: usize,
    channels: usize,
    out: &mut [u8],
    frame: impl Fn(usize) -> &'a [u8],
) {
    if k == 1 {
        out.copy_from_slice(frame(0));
        return;
    }
    for f in 0..k {
        for (dst, src) in out
            .chunks_exact_mut(k * channels)
            .zip(frame(f).chunks_exact(channels))
        {
            dst[f * channels..(f + 1) * channels].copy_from_slice(src);
        }
    }
}

/// The actor's stacked observation: push each frame as it is rendered and
/// act on [`FrameStacker::observation`]. Allocates nothing after
/// [`FrameStacker::new`].
///
/// ```text
/// t = 0:  let obs = stacker.reset(frame)?;   // the first frame, k times
/// t > 0:  let obs = stacker.push(frame)?;    // frames t-k+1 .. t
///         policy.act(obs)?;  policy.discriminator_score(obs)?;
/// ```
#[derive(Debug, Clone)]
pub struct FrameStacker {
    frame_len: usize,
    /// Bytes per pixel of one frame (the whole vector for a state).
    channels: usize,
    stack: usize,
    /// The last `stack` frames, a ring.
    history: Vec<u8>,
    /// Ring index of the newest frame.
    newest: usize,
    observation: Vec<u8>,
}

impl FrameStacker {
    /// A stacker for the observation of `config` (`env.frame_stack`
    /// frames; a state vector is passed through).
    pub fn new(config: &Config) -> Self {
        Self::for_spec(ObsSpec::from_config(config))
    }

    /// A stacker for `obs`.
    pub fn for_spec(obs: ObsSpec) -> Self {
        let stack = obs.stack().max(1);
        let frame_len = obs.bytes() / stack;
        let channels = match obs {
            ObsSpec::Pixels { .. } => 3,
            ObsSpec::State { .. } => frame_len,
        };
        Self {
            frame_len,
            channels,
            stack,
            history: vec![0; stack * frame_len],
            newest: 0,
            observation: vec![0; stack * frame_len],
        }
    }

    /// Frames per observation.
    pub fn stack(&self) -> usize {
        self.stack
    }

    /// Bytes of one pushed frame.
    pub fn frame_len(&self) -> usize {
        self.frame_len
    }

    fn check(&self, frame: &[u8]) -> Result<(), AgentError> {
        if frame.len() == self.frame_len {
            Ok(())
        } else {
            Err(AgentError::LengthMismatch {
                name: "frame_stack frame",
                expected: self.frame_len,
                got: frame.len(),
            })
        }
    }

    /// Starts an episode on its first frame: every slot of the stack holds
    /// it. Returns the observation.
    pub fn reset(&mut self, first: &[u8]) -> Result<&[u8], AgentError> {
        self.check(first)?;
        for slot in self.history.chunks_exact_mut(self.frame_len) {
            slot.copy_from_slice(first);
        }
        self.newest = 0;
        self.restack();
        Ok(&self.observation)
    }

    /// Appends the episode's next frame (dropping the oldest). Returns the
    /// observation.
    pub fn push(&mut self, frame: &[u8]) -> Result<&[u8], AgentError> {
        self.check(frame)?;
        self.newest = (self.newest + 1) % self.stack;
        let at = self.newest * self.frame_len;
        self.history[at..at + self.frame_len].copy_from_slice(frame);
        self.restack();
        Ok(&self.observation)
    }

    /// The current stacked observation ([`ObsSpec::bytes`] long).
    pub fn observation(&self) -> &[u8] {
        &self.observation
    }

    fn restack(&mut self) {
        let (k, fl, newest) = (self.stack, self.frame_len, self.newest);
        let history = &self.history;
        stack_frames(k, self.channels, &mut self.observation, |f| {
            // f = k - 1 is the newest frame.
            let slot = (newest + 1 + f) % k;
            &history[slot * fl..(slot + 1) * fl]
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn frame(t: u8) -> Vec<u8> {
        (0..2 * 2 * 3).map(|i| t * 16 + i as u8).collect()
    }

    /// The stacked pixel `p` of `obs`: `k` frames' RGB.
    fn pixel(obs: &[u8], k: usize, p: usize) -> &[u8] {
        &obs[p * 3 * k..(p + 1) * 3 * k]
    }

    #[test]
    fn a_stack_holds_the_last_frames_oldest_first_and_restarts_per_episode() {
        let mut s = FrameStacker::for_spec(ObsSpec::Pixels { size: 2, stack: 3 });
        let obs = s.reset(&frame(1)).unwrap().to_vec();
        assert_eq!(obs.len(), 2 * 2 * 9);
        for p in 0..4 {
            let px = &frame(1)[3 * p..3 * p + 3];
            assert_eq!(pixel(&obs, 3, p), [px, px, px].concat());
        }
        s.push(&frame(2)).unwrap();
        s.push(&frame(3)).unwrap();
        let obs = s.push(&frame(4)).unwrap().to_vec();
        for p in 0..4 {
            let want: Vec<u8> = [2, 3, 4]
                .iter()
                .flat_map(|&t| frame(t)[3 * p..3 * p + 3].to_vec())
                .collect();
            assert_eq!(pixel(&obs, 3, p), want, "frames 2, 3, 4 at pixel {p}");
        }
        // A new episode: nothing of the last one remains.
        let obs = s.reset(&frame(9)).unwrap();
        assert!(
            obs.chunks_exact(12).all(|c| c.iter().all(|&v| v / 16 == 9)),
            "{obs:?}"
        );
        assert!(s.push(&[0; 5]).is_err());
    }

    /// The acting networks of a stacked config act on the stacker's
    /// observation and refuse a lone frame.
    #[test]
    fn acting_networks_take_the_stacked_observation() {
        let mut c = Config::default();
        c.env.image_size = 8;
        c.env.frame_stack = 4;
        c.network.encoder_channels = vec![4];
        c.network.feature_dim = 6;
        c.network.head_hidden = vec![8];
        let learner = crate::Learner::new(&c).unwrap();
        let mut blob = vec![0u8; learner.blob_len()];
        learner.write_blob(&mut blob).unwrap();
        let mut acting = crate::ActingNetworks::from_blob(&blob, &c).unwrap();
        let mut stacker = FrameStacker::new(&c);
        assert_eq!((stacker.stack(), stacker.frame_len()), (4, 8 * 8 * 3));
        let frame = vec![100u8; 8 * 8 * 3];
        let obs = stacker.reset(&frame).unwrap();
        assert_eq!(obs.len(), 8 * 8 * 12);
        assert_eq!(acting.act(obs).unwrap().len(), 9);
        assert!(acting.discriminator_score(obs).unwrap() > 0.0);
        assert!(
            acting.act(&frame).is_err(),
            "one frame is not an observation"
        );
    }

    #[test]
    fn one_frame_is_passed_through() {
        let mut s = FrameStacker::for_spec(ObsSpec::Pixels { size: 2, stack: 1 });
        assert_eq!(s.reset(&frame(1)).unwrap(), frame(1));
        assert_eq!(s.push(&frame(2)).unwrap(), frame(2));
        let mut st = FrameStacker::for_spec(ObsSpec::State { dim: 3 });
        assert_eq!(st.push(&[1; 12]).unwrap(), [1; 12]);
    }
}
