use crate::protobuf::decode_raw_image;
use crate::{
    ACTION_TOPIC, DATASET_METADATA, DatasetInfo, DemoError, EPISODE_TOPIC, EpisodeRecord,
    FORMAT_VERSION, FRAME_TOPIC, PHYSICS_TOPIC, REWARD_TOPIC,
};
use mcap::read::{ChunkReader, parse_record};
use mcap::records::{Record, op};
use serde::Deserialize;
use std::collections::HashMap;
use std::fs::File;
use std::io::{BufReader, Read};
use std::os::unix::fs::FileExt;
use std::path::{Path, PathBuf};

/// Opcode and length prefix of every MCAP record.
const RECORD_PREFIX: u64 = 9;
/// A footer record (prefix + 20 bytes) followed by the closing magic.
const FOOTER_TAIL: u64 = RECORD_PREFIX + 20 + 8;

/// The frames of one episode, in step order.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Frames {
    pub width: u32,
    pub height: u32,
    /// Number of frames: the episode's length.
    pub count: usize,
    /// `count * height * width * 3` bytes, RGB u8, frame after frame, each
    /// row-major with row 0 at the top.
    pub data: Vec<u8>,
}

impl Frames {
    /// Bytes of one frame.
    pub fn frame_bytes(&self) -> usize {
        self.width as usize * self.height as usize * 3
    }

    /// Frame `i` (RGB, `height * width * 3` bytes). Panics if `i >= count`.
    pub fn frame(&self, i: usize) -> &[u8] {
        let n = self.frame_bytes();
        &self.data[i * n..(i + 1) * n]
    }
}

/// Everything but the frames of one episode, step by step: for analysis and
/// for baselines that need the expert's actions (behaviour cloning).
/// Non-finite values (stored as JSON `null`) read back as NaN.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeSteps {
    /// Number of steps.
    pub length: usize,
    pub action_dim: usize,
    /// `length * action_dim` values, step after step.
    pub actions: Vec<f32>,
    pub sparse_rewards: Vec<f32>,
    pub dense_rewards: Vec<f32>,
    pub qpos: Vec<Vec<f64>>,
    pub qvel: Vec<Vec<f64>>,
    pub block_poses: Vec<Vec<[f64; 7]>>,
}

/// What [`DemoReader::open`] dropped from a damaged or unfinished file.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Recovery {
    /// Byte offset of the first record that could not be read.
    pub offset: u64,
    /// Why reading stopped there.
    pub reason: String,
    /// Frames read after the last complete episode (dropped).
    pub frames_dropped: usize,
}

/// A top-level record (a chunk, or a message outside chunks) holding some
/// of an episode's messages.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct RecordRef {
    offset: u64,
    /// Body length (without the 9-byte prefix).
    len: u64,
}

#[derive(Debug, Clone)]
struct EpisodeIndex {
    records: Vec<RecordRef>,
    /// Log-time range of the episode's steps, inclusive.
    first_ns: u64,
    last_ns: u64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Topic {
    Frame,
    Action,
    Physics,
    Reward,
    Episode,
    Other,
}

impl Topic {
    fn of(topic: &str) -> Topic {
        match topic {
            FRAME_TOPIC => Topic::Frame,
            ACTION_TOPIC => Topic::Action,
            PHYSICS_TOPIC => Topic::Physics,
            REWARD_TOPIC => Topic::Reward,
            EPISODE_TOPIC => Topic::Episode,
            _ => Topic::Other,
        }
    }

    fn is_step(self) -> bool {
        matches!(
            self,
            Topic::Frame | Topic::Action | Topic::Physics | Topic::Reward
        )
    }
}

/// Reads a demonstration dataset.
///
/// `open` scans the file once from the start (decompressing every chunk, so
/// it checks every frame's size and every chunk's CRC) and keeps an index:
/// per episode, the file offsets of the chunks that hold it. Memory: the
/// index (a few words per chunk) plus one chunk while scanning; frames are
/// read from the file only by `load_frames`, which decompresses just that
/// episode's chunks.
///
/// A file without a valid footer (an interrupted recording) is read up to
/// the first record that is cut off or unreadable; the episodes whose
/// `/episode` record was read are kept and [`DemoReader::recovery`] says
/// what was dropped. In a file with a valid footer any unreadable record is
/// an error.
pub struct DemoReader {
    path: PathBuf,
    file: File,
    info: DatasetInfo,
    episodes: Vec<EpisodeRecord>,
    index: Vec<EpisodeIndex>,
    topics: HashMap<u16, Topic>,
    recovery: Option<Recovery>,
}

impl std::fmt::Debug for DemoReader {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DemoReader")
            .field("path", &self.path)
            .field("info", &self.info)
            .field("episodes", &self.episodes.len())
            .field("recovery", &self.recovery)
            .finish_non_exhaustive()
    }
}

impl DemoReader {
    /// Opens and indexes a dataset.
    pub fn open(path: impl AsRef<Path>) -> Result<Self, DemoError> {
        let path = path.as_ref().to_path_buf();
        let file = File::open(&path).map_err(|source| match source.kind() {
            std::io::ErrorKind::NotFound => DemoError::NotFound { path: path.clone() },
            _ => DemoError::Io {
                path: path.clone(),
                source,
            },
        })?;
        let io_error = |source| DemoError::Io {
            path: path.clone(),
            source,
        };
        let file_len = file.metadata().map_err(io_error)?.len();
        let mut magic = [0u8; 8];
        if file_len < 8 {
            return Err(DemoError::NotMcap { path });
        }
        file.read_exact_at(&mut magic, 0).map_err(io_error)?;
        if magic != mcap::MAGIC {
            return Err(DemoError::NotMcap { path });
        }
        let finished = has_valid_footer(&file, file_len).map_err(io_error)?;

        let mut scan = Scan::new(path.clone());
        let stop = scan.run(&file, file_len);
        let recovery = match stop {
            Ok(()) => None,
            Err(Stop::Fatal(error)) => return Err(error),
            Err(Stop::Damaged { offset, reason }) if finished => {
                return Err(DemoError::Corrupt {
                    path,
                    offset,
                    reason,
                });
            }
            Err(Stop::Damaged { offset, reason }) => Some(Recovery {
                offset,
                reason,
                frames_dropped: scan.pending.frames,
            }),
        };
        let recovery = match (recovery, scan.pending.frames) {
            (None, 0) => None,
            (None, frames) => Some(Recovery {
                offset: file_len,
                reason: "the last episode has no /episode record (it was not finished)".to_string(),
                frames_dropped: frames,
            }),
            (some, _) => some,
        };
        if let Some(recovery) = &recovery {
            if scan.episodes.is_empty() {
                return Err(DemoError::Truncated {
                    path,
                    offset: recovery.offset,
                    reason: recovery.reason.clone(),
                    frames_dropped: recovery.frames_dropped,
                });
            }
            tracing::warn!(
                path = %path.display(),
                offset = recovery.offset,
                reason = %recovery.reason,
                episodes_kept = scan.episodes.len(),
                frames_dropped = recovery.frames_dropped,
                "demonstration file is incomplete; keeping its complete episodes"
            );
        }
        if !scan.topics.values().any(|&topic| topic == Topic::Frame) {
            return Err(DemoError::NoFrameChannel {
                path,
                topic: FRAME_TOPIC,
            });
        }
        let Some(info) = scan.info else {
            return Err(DemoError::MissingDatasetInfo {
                path,
                name: DATASET_METADATA,
            });
        };
        let (episodes, index) = scan.episodes.into_iter().unzip();
        Ok(Self {
            path,
            file,
            info,
            episodes,
            index,
            topics: scan.topics,
            recovery,
        })
    }

    /// The file this reader reads.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The dataset header.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// The complete episodes, in file order.
    pub fn episodes(&self) -> &[EpisodeRecord] {
        &self.episodes
    }

    /// What was dropped while opening a damaged or unfinished file; `None`
    /// for a complete file.
    pub fn recovery(&self) -> Option<&Recovery> {
        self.recovery.as_ref()
    }

    /// Total frames of the complete episodes.
    pub fn frame_count(&self) -> usize {
        self.episodes.iter().map(|e| e.length as usize).sum()
    }

    fn position(&self, episode: u32) -> Result<usize, DemoError> {
        self.episodes
            .iter()
            .position(|record| record.index == episode)
            .ok_or(DemoError::EpisodeNotFound {
                path: self.path.clone(),
                episode,
            })
    }

    /// The frames of the episode whose [`EpisodeRecord::index`] is
    /// `episode`, read and decompressed from its chunks only.
    pub fn load_frames(&self, episode: u32) -> Result<Frames, DemoError> {
        let position = self.position(episode)?;
        let length = self.episodes[position].length as usize;
        let frame_bytes = self.info.frame_bytes();
        let mut data = Vec::with_capacity(length * frame_bytes);
        let mut count = 0usize;
        self.for_each_message(position, |topic, offset, bytes| {
            if topic != Topic::Frame {
                return Ok(());
            }
            let image = decode_raw_image(bytes).map_err(|error| self.corrupt(offset, error))?;
            if image.data.len() != frame_bytes || count == length {
                return Err(self.corrupt(offset, "frame size or count changed since open"));
            }
            data.extend_from_slice(image.data);
            count += 1;
            Ok(())
        })?;
        if count != length {
            return Err(self.corrupt(
                0,
                format!("episode {episode} has {count} frames, its record says {length}"),
            ));
        }
        Ok(Frames {
            width: self.info.width,
            height: self.info.height,
            count,
            data,
        })
    }

    /// The frames of every complete episode, in the order of
    /// [`DemoReader::episodes`]. Holds all of them in memory at once.
    pub fn load_all_frames(&self) -> Result<Vec<Frames>, DemoError> {
        self.episodes
            .iter()
            .map(|record| self.load_frames(record.index))
            .collect()
    }

    /// Actions, rewards and physical state of one episode.
    pub fn load_steps(&self, episode: u32) -> Result<EpisodeSteps, DemoError> {
        let position = self.position(episode)?;
        let length = self.episodes[position].length as usize;
        let action_dim = self.info.action_dim as usize;
        let mut steps = EpisodeSteps {
            length,
            action_dim,
            actions: Vec::with_capacity(length * action_dim),
            sparse_rewards: Vec::with_capacity(length),
            dense_rewards: Vec::with_capacity(length),
            qpos: Vec::with_capacity(length),
            qvel: Vec::with_capacity(length),
            block_poses: Vec::with_capacity(length),
        };
        self.for_each_message(position, |topic, offset, bytes| {
            let json = |error: serde_json::Error| self.corrupt(offset, error);
            match topic {
                Topic::Action => {
                    let message: ActionIn = serde_json::from_slice(bytes).map_err(json)?;
                    if message.action.len() != action_dim {
                        return Err(self.corrupt(
                            offset,
                            format!(
                                "action of step {} has {} values, expected {action_dim}",
                                message.step,
                                message.action.len()
                            ),
                        ));
                    }
                    steps
                        .actions
                        .extend(message.action.iter().map(|v| v.unwrap_or(f32::NAN)));
                }
                Topic::Reward => {
                    let message: RewardIn = serde_json::from_slice(bytes).map_err(json)?;
                    steps
                        .sparse_rewards
                        .push(message.sparse.unwrap_or(f32::NAN));
                    steps.dense_rewards.push(message.dense.unwrap_or(f32::NAN));
                }
                Topic::Physics => {
                    let message: PhysicsIn = serde_json::from_slice(bytes).map_err(json)?;
                    let nan = |v: &Option<f64>| v.unwrap_or(f64::NAN);
                    steps.qpos.push(message.qpos.iter().map(nan).collect());
                    steps.qvel.push(message.qvel.iter().map(nan).collect());
                    steps.block_poses.push(
                        message
                            .block_poses
                            .iter()
                            .map(|pose| pose.map(|v| v.unwrap_or(f64::NAN)))
                            .collect(),
                    );
                }
                _ => {}
            }
            Ok(())
        })?;
        let counts = [
            steps.actions.len() / action_dim.max(1),
            steps.sparse_rewards.len(),
            steps.qpos.len(),
        ];
        if counts.iter().any(|&count| count != length) {
            return Err(self.corrupt(
                0,
                format!(
                    "episode {episode} has {counts:?} (actions, rewards, physics) steps, its \
                     record says {length}"
                ),
            ));
        }
        Ok(steps)
    }

    fn corrupt(&self, offset: u64, reason: impl std::fmt::Display) -> DemoError {
        DemoError::Corrupt {
            path: self.path.clone(),
            offset,
            reason: reason.to_string(),
        }
    }

    /// Calls `f(topic, record offset, message bytes)` for every step message
    /// of the episode at `position`, in file order.
    fn for_each_message(
        &self,
        position: usize,
        mut f: impl FnMut(Topic, u64, &[u8]) -> Result<(), DemoError>,
    ) -> Result<(), DemoError> {
        let episode = &self.index[position];
        let mut buffer = Vec::new();
        for record in &episode.records {
            buffer.resize(record.len as usize, 0);
            self.file
                .read_exact_at(&mut buffer, record.offset + RECORD_PREFIX)
                .map_err(|source| DemoError::Io {
                    path: self.path.clone(),
                    source,
                })?;
            let mut opcode = [0u8; 1];
            self.file
                .read_exact_at(&mut opcode, record.offset)
                .map_err(|source| DemoError::Io {
                    path: self.path.clone(),
                    source,
                })?;
            let mut visit = |channel_id: u16, log_time: u64, data: &[u8]| {
                let topic = self.topics.get(&channel_id).copied();
                match topic {
                    Some(topic)
                        if topic.is_step()
                            && (episode.first_ns..=episode.last_ns).contains(&log_time) =>
                    {
                        f(topic, record.offset, data)
                    }
                    _ => Ok(()),
                }
            };
            match parse_record(opcode[0], &buffer).map_err(|e| self.corrupt(record.offset, e))? {
                Record::Chunk { header, data } => {
                    let chunk = ChunkReader::new(header, &data)
                        .map_err(|e| self.corrupt(record.offset, e))?;
                    for inner in chunk {
                        if let Record::Message { header, data } =
                            inner.map_err(|e| self.corrupt(record.offset, e))?
                        {
                            visit(header.channel_id, header.log_time, &data)?;
                        }
                    }
                }
                Record::Message { header, data } => {
                    visit(header.channel_id, header.log_time, &data)?
                }
                _ => return Err(self.corrupt(record.offset, "index points at a wrong record")),
            }
        }
        Ok(())
    }
}

#[derive(Deserialize)]
struct ActionIn {
    step: u32,
    action: Vec<Option<f32>>,
}

#[derive(Deserialize)]
struct RewardIn {
    sparse: Option<f32>,
    dense: Option<f32>,
}

#[derive(Deserialize)]
struct PhysicsIn {
    qpos: Vec<Option<f64>>,
    qvel: Vec<Option<f64>>,
    block_poses: Vec<[Option<f64>; 7]>,
}

/// Whether the file ends with a footer record and the closing magic, as a
/// finished MCAP file does.
fn has_valid_footer(file: &File, file_len: u64) -> std::io::Result<bool> {
    if file_len < 8 + FOOTER_TAIL {
        return Ok(false);
    }
    let mut tail = [0u8; FOOTER_TAIL as usize];
    file.read_exact_at(&mut tail, file_len - FOOTER_TAIL)?;
    let length = u64::from_le_bytes(tail[1..9].try_into().expect("8 bytes"));
    Ok(tail[0] == op::FOOTER && length == 20 && tail[29..] == *mcap::MAGIC)
}

/// Why a scan stopped before the end of the data section.
enum Stop {
    /// An error that no recovery can hide (a frame of the wrong size).
    Fatal(DemoError),
    /// A record that is cut off or unreadable at `offset`.
    Damaged { offset: u64, reason: String },
}

#[derive(Default)]
struct Pending {
    frames: usize,
    records: Vec<RecordRef>,
    first_ns: Option<u64>,
    last_ns: u64,
}

struct Scan {
    path: PathBuf,
    info: Option<DatasetInfo>,
    topics: HashMap<u16, Topic>,
    pending: Pending,
    episodes: Vec<(EpisodeRecord, EpisodeIndex)>,
}

impl Scan {
    fn new(path: PathBuf) -> Self {
        Self {
            path,
            info: None,
            topics: HashMap::new(),
            pending: Pending::default(),
            episodes: Vec::new(),
        }
    }

    /// Walks the data section record by record, from just after the magic
    /// to the DataEnd record.
    fn run(&mut self, file: &File, file_len: u64) -> Result<(), Stop> {
        let mut reader = BufReader::with_capacity(1 << 20, file);
        let mut skip_magic = [0u8; 8];
        let io = |offset: u64| {
            move |error: std::io::Error| Stop::Damaged {
                offset,
                reason: format!("read failed: {error}"),
            }
        };
        reader.read_exact(&mut skip_magic).map_err(io(0))?;
        let mut offset = 8u64;
        let mut body = Vec::new();
        loop {
            if offset == file_len {
                return Err(Stop::Damaged {
                    offset,
                    reason: "the file ends without a DataEnd record (the recording did not finish)"
                        .to_string(),
                });
            }
            if file_len - offset < RECORD_PREFIX {
                return Err(Stop::Damaged {
                    offset,
                    reason: "the file ends inside a record header".to_string(),
                });
            }
            let mut prefix = [0u8; RECORD_PREFIX as usize];
            reader.read_exact(&mut prefix).map_err(io(offset))?;
            let opcode = prefix[0];
            let len = u64::from_le_bytes(prefix[1..].try_into().expect("8 bytes"));
            let available = file_len - offset - RECORD_PREFIX;
            if len > available {
                return Err(Stop::Damaged {
                    offset,
                    reason: format!(
                        "record (opcode {opcode:#04x}) declares {len} bytes, only {available} remain"
                    ),
                });
            }
            body.resize(len as usize, 0);
            reader.read_exact(&mut body).map_err(io(offset))?;
            let here = RecordRef { offset, len };
            offset += RECORD_PREFIX + len;
            let damaged = |error: mcap::McapError| Stop::Damaged {
                offset: here.offset,
                reason: format!("unreadable record (opcode {opcode:#04x}): {error}"),
            };
            match opcode {
                op::DATA_END => return Ok(()),
                op::FOOTER => {
                    return Err(Stop::Damaged {
                        offset: here.offset,
                        reason: "footer before the DataEnd record".to_string(),
                    });
                }
                op::CHUNK => {
                    let Record::Chunk { header, data } =
                        parse_record(opcode, &body).map_err(damaged)?
                    else {
                        unreachable!("a chunk opcode parses as a chunk");
                    };
                    let chunk = ChunkReader::new(header, &data).map_err(damaged)?;
                    // Records are handled only once the whole chunk has
                    // decompressed with a correct CRC, so a damaged chunk
                    // adds nothing.
                    let records = chunk.collect::<Result<Vec<_>, _>>().map_err(damaged)?;
                    for record in records {
                        self.handle(record, here)?;
                    }
                }
                op::SCHEMA | op::CHANNEL | op::MESSAGE | op::METADATA => {
                    let record = parse_record(opcode, &body).map_err(damaged)?;
                    self.handle(record, here)?;
                }
                // Header, message and chunk indexes, attachments and
                // unknown records carry nothing this reader needs.
                _ => {}
            }
        }
    }

    fn damaged(&self, at: RecordRef, reason: String) -> Stop {
        Stop::Damaged {
            offset: at.offset,
            reason,
        }
    }

    fn handle(&mut self, record: Record<'_>, at: RecordRef) -> Result<(), Stop> {
        match record {
            Record::Metadata(metadata) if metadata.name == DATASET_METADATA => {
                self.info = Some(self.parse_info(&metadata.metadata)?);
            }
            Record::Channel(channel) => {
                let topic = Topic::of(&channel.topic);
                let expected = if topic == Topic::Frame {
                    "protobuf"
                } else {
                    "json"
                };
                if topic != Topic::Other && channel.message_encoding != expected {
                    return Err(self.damaged(
                        at,
                        format!(
                            "channel {} has message encoding {}, expected {expected}",
                            channel.topic, channel.message_encoding
                        ),
                    ));
                }
                self.topics.insert(channel.id, topic);
            }
            Record::Message { header, data } => {
                let Some(&topic) = self.topics.get(&header.channel_id) else {
                    return Err(self.damaged(
                        at,
                        format!("message on unknown channel {}", header.channel_id),
                    ));
                };
                if topic.is_step() {
                    let pending = &mut self.pending;
                    if pending.records.last() != Some(&at) {
                        pending.records.push(at);
                    }
                    pending.first_ns.get_or_insert(header.log_time);
                    pending.last_ns = pending.last_ns.max(header.log_time);
                }
                match topic {
                    Topic::Frame => self.check_frame(&data, at)?,
                    Topic::Episode => self.close_episode(&data, at)?,
                    _ => {}
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn parse_info(
        &self,
        metadata: &std::collections::BTreeMap<String, String>,
    ) -> Result<DatasetInfo, Stop> {
        let get = |key: &'static str| -> Result<&String, Stop> {
            metadata.get(key).ok_or_else(|| {
                Stop::Fatal(DemoError::BadDatasetInfo {
                    path: self.path.clone(),
                    key,
                    value: String::new(),
                    reason: "missing",
                })
            })
        };
        let number = |key: &'static str| -> Result<u32, Stop> {
            let value = get(key)?;
            value.parse::<u32>().map_err(|_| {
                Stop::Fatal(DemoError::BadDatasetInfo {
                    path: self.path.clone(),
                    key,
                    value: value.clone(),
                    reason: "not an unsigned integer",
                })
            })
        };
        let format = get("format")?;
        if format != FORMAT_VERSION {
            return Err(Stop::Fatal(DemoError::BadDatasetInfo {
                path: self.path.clone(),
                key: "format",
                value: format.clone(),
                reason: "unsupported dataset format version (this reader knows \"1\")",
            }));
        }
        Ok(DatasetInfo {
            task: get("task")?.clone(),
            width: number("width")?,
            height: number("height")?,
            action_dim: number("action_dim")?,
        })
    }

    fn check_frame(&mut self, data: &[u8], at: RecordRef) -> Result<(), Stop> {
        let Some(info) = &self.info else {
            return Err(Stop::Fatal(DemoError::MissingDatasetInfo {
                path: self.path.clone(),
                name: DATASET_METADATA,
            }));
        };
        let image = decode_raw_image(data)
            .map_err(|error| self.damaged(at, format!("bad foxglove.RawImage: {error}")))?;
        let size_ok = image.width == info.width
            && image.height == info.height
            && image.encoding == "rgb8"
            && image.step == 3 * image.width
            && image.data.len() == info.frame_bytes();
        if !size_ok {
            return Err(Stop::Fatal(DemoError::FrameSizeMismatch {
                path: self.path.clone(),
                episode_ordinal: self.episodes.len(),
                step: self.pending.frames,
                expected: format!(
                    "{}x{} rgb8 ({} bytes)",
                    info.width,
                    info.height,
                    info.frame_bytes()
                ),
                got: format!(
                    "{}x{} {} with step {} ({} bytes)",
                    image.width,
                    image.height,
                    image.encoding,
                    image.step,
                    image.data.len()
                ),
            }));
        }
        self.pending.frames += 1;
        Ok(())
    }

    fn close_episode(&mut self, data: &[u8], at: RecordRef) -> Result<(), Stop> {
        let record: EpisodeRecord = serde_json::from_slice(data)
            .map_err(|error| self.damaged(at, format!("bad /episode record: {error}")))?;
        let pending = std::mem::take(&mut self.pending);
        if pending.frames != record.length as usize {
            return Err(self.damaged(
                at,
                format!(
                    "episode {} records length {} but has {} frames",
                    record.index, record.length, pending.frames
                ),
            ));
        }
        let index = EpisodeIndex {
            records: pending.records,
            first_ns: pending.first_ns.unwrap_or(0),
            last_ns: pending.last_ns,
        };
        self.episodes.push((record, index));
        Ok(())
    }
}
