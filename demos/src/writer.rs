use crate::protobuf::{RAW_IMAGE_SCHEMA, encode_raw_image, raw_image_descriptor_set};
use crate::{
    ACTION_TOPIC, CAMERA_FRAME_ID, DATASET_METADATA, DatasetInfo, DemoError, DemoStep,
    EPISODE_GAP_NS, EPISODE_TOPIC, EpisodeRecord, FORMAT_VERSION, FRAME_TOPIC, PHYSICS_TOPIC,
    REWARD_TOPIC, STEP_PERIOD_NS, Split,
};
use mcap::records::{MessageHeader, Metadata};
use mcap::{Compression, WriteOptions};
use serde::Serialize;
use std::collections::{BTreeMap, HashSet};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// Target uncompressed chunk size: about 80 frames of 128x128, large enough
/// for zstd to compress well, small enough that a reader holds one chunk.
const CHUNK_BYTES: u64 = 4 * 1024 * 1024;

const ACTION_SCHEMA: &str = r#"{"title":"demos.Action","type":"object","properties":{"step":{"type":"integer"},"action":{"type":"array","items":{"type":"number"}}}}"#;
const PHYSICS_SCHEMA: &str = r#"{"title":"demos.Physics","type":"object","properties":{"step":{"type":"integer"},"qpos":{"type":"array","items":{"type":"number"}},"qvel":{"type":"array","items":{"type":"number"}},"block_poses":{"type":"array","items":{"type":"array","items":{"type":"number"},"minItems":7,"maxItems":7}}}}"#;
const REWARD_SCHEMA: &str = r#"{"title":"demos.Reward","type":"object","properties":{"step":{"type":"integer"},"sparse":{"type":"number"},"dense":{"type":"number"}}}"#;
const EPISODE_SCHEMA: &str = r#"{"title":"demos.Episode","type":"object","properties":{"index":{"type":"integer"},"split":{"type":"string","enum":["train","validation","non-expert"]},"seed":{"type":"integer"},"length":{"type":"integer"},"success":{"type":"boolean"}}}"#;

#[derive(Serialize)]
struct ActionMessage<'a> {
    step: u32,
    action: &'a [f32],
}

#[derive(Serialize)]
struct PhysicsMessage<'a> {
    step: u32,
    qpos: &'a [f64],
    qvel: &'a [f64],
    block_poses: &'a [[f64; 7]],
}

#[derive(Serialize)]
struct RewardMessage {
    step: u32,
    sparse: f32,
    dense: f32,
}

/// Adds a JSON channel whose schema is a JSON Schema document.
fn json_channel(
    mcap: &mut mcap::Writer<BufWriter<File>>,
    topic: &str,
    schema_name: &str,
    schema: &str,
) -> Result<u16, mcap::McapError> {
    let schema_id = mcap.add_schema(schema_name, "jsonschema", schema.as_bytes())?;
    mcap.add_channel(schema_id, topic, "json", &BTreeMap::new())
}

struct Channels {
    frame: u16,
    action: u16,
    physics: u16,
    reward: u16,
    episode: u16,
}

struct OpenEpisode {
    index: u32,
    split: Split,
    seed: u64,
    start_ns: u64,
    steps: u32,
}

/// Writes a demonstration dataset, one episode at a time.
///
/// `begin_episode`, then one `write_step` per control step, then
/// `end_episode`; `finish` writes the MCAP summary and footer. Message
/// buffers are reused, so writing a step allocates nothing once the first
/// step has sized them.
pub struct DemoWriter {
    path: PathBuf,
    info: DatasetInfo,
    mcap: mcap::Writer<BufWriter<File>>,
    channels: Channels,
    episode: Option<OpenEpisode>,
    written_indices: HashSet<u32>,
    next_start_ns: u64,
    message: Vec<u8>,
}

impl DemoWriter {
    /// Creates (or replaces) the file at `path` and writes the dataset
    /// header, schemas and channels.
    pub fn create(path: impl AsRef<Path>, info: DatasetInfo) -> Result<Self, DemoError> {
        let path = path.as_ref().to_path_buf();
        if info.width == 0 || info.height == 0 {
            return Err(DemoError::BadDatasetInfo {
                path,
                key: "width/height",
                value: format!("{}x{}", info.width, info.height),
                reason: "frames must have at least one pixel",
            });
        }
        let file = File::create(&path).map_err(|source| DemoError::Io {
            path: path.clone(),
            source,
        })?;
        let write_error = |path: &Path| {
            let path = path.to_path_buf();
            move |source| DemoError::Write { path, source }
        };
        let mut mcap = WriteOptions::new()
            .compression(Some(Compression::Zstd))
            .chunk_size(Some(CHUNK_BYTES))
            // One thread: actors and recorders run one per core.
            .compression_threads(0)
            .profile("")
            .library(concat!("demos/", env!("CARGO_PKG_VERSION"), " (mcap-rust)"))
            .create(BufWriter::new(file))
            .map_err(write_error(&path))?;

        let metadata = BTreeMap::from([
            ("format".to_string(), FORMAT_VERSION.to_string()),
            ("task".to_string(), info.task.clone()),
            ("width".to_string(), info.width.to_string()),
            ("height".to_string(), info.height.to_string()),
            ("action_dim".to_string(), info.action_dim.to_string()),
        ]);
        mcap.write_metadata(&Metadata {
            name: DATASET_METADATA.to_string(),
            metadata,
        })
        .map_err(write_error(&path))?;

        let no_metadata = BTreeMap::new();
        let channels = (|| -> Result<Channels, mcap::McapError> {
            let frame_schema =
                mcap.add_schema(RAW_IMAGE_SCHEMA, "protobuf", &raw_image_descriptor_set())?;
            let frame = mcap.add_channel(frame_schema, FRAME_TOPIC, "protobuf", &no_metadata)?;
            Ok(Channels {
                frame,
                action: json_channel(&mut mcap, ACTION_TOPIC, "demos.Action", ACTION_SCHEMA)?,
                physics: json_channel(&mut mcap, PHYSICS_TOPIC, "demos.Physics", PHYSICS_SCHEMA)?,
                reward: json_channel(&mut mcap, REWARD_TOPIC, "demos.Reward", REWARD_SCHEMA)?,
                episode: json_channel(&mut mcap, EPISODE_TOPIC, "demos.Episode", EPISODE_SCHEMA)?,
            })
        })()
        .map_err(write_error(&path))?;
        // Header, metadata, schemas and channels reach the file now, so even
        // a recording killed during its first episode leaves a readable file.
        mcap.flush().map_err(write_error(&path))?;

        let message_capacity = info.frame_bytes() + 64;
        Ok(Self {
            path,
            info,
            mcap,
            channels,
            episode: None,
            written_indices: HashSet::new(),
            next_start_ns: 0,
            message: Vec::with_capacity(message_capacity),
        })
    }

    /// The dataset header this writer was created with.
    pub fn info(&self) -> &DatasetInfo {
        &self.info
    }

    /// Starts episode `index` (unique within the file) of `split`, whose
    /// environment was reset with `seed`.
    pub fn begin_episode(&mut self, index: u32, split: Split, seed: u64) -> Result<(), DemoError> {
        if let Some(open) = &self.episode {
            return Err(self.sequence_error(
                "begin_episode",
                format!("while episode {} is still open", open.index),
            ));
        }
        if self.written_indices.contains(&index) {
            return Err(DemoError::DuplicateEpisode {
                path: self.path.clone(),
                index,
            });
        }
        self.episode = Some(OpenEpisode {
            index,
            split,
            seed,
            start_ns: self.next_start_ns,
            steps: 0,
        });
        Ok(())
    }

    /// Appends one step to the open episode.
    pub fn write_step(&mut self, step: &DemoStep<'_>) -> Result<(), DemoError> {
        let Some(open) = &self.episode else {
            return Err(self.sequence_error("write_step", "outside an episode".to_string()));
        };
        self.check_length("frame", self.info.frame_bytes(), step.frame.len())?;
        self.check_length("action", self.info.action_dim as usize, step.action.len())?;
        let index = open.steps;
        let log_time = open.start_ns + u64::from(index) * STEP_PERIOD_NS;

        self.message.clear();
        encode_raw_image(
            &mut self.message,
            log_time,
            CAMERA_FRAME_ID,
            self.info.width,
            self.info.height,
            step.frame,
        );
        self.write_message(self.channels.frame, index, log_time)?;

        self.write_json(
            self.channels.action,
            index,
            log_time,
            &ActionMessage {
                step: index,
                action: step.action,
            },
        )?;
        self.write_json(
            self.channels.physics,
            index,
            log_time,
            &PhysicsMessage {
                step: index,
                qpos: step.qpos,
                qvel: step.qvel,
                block_poses: step.block_poses,
            },
        )?;
        self.write_json(
            self.channels.reward,
            index,
            log_time,
            &RewardMessage {
                step: index,
                sparse: step.sparse_reward,
                dense: step.dense_reward,
            },
        )?;
        if let Some(open) = &mut self.episode {
            open.steps += 1;
        }
        Ok(())
    }

    /// Closes the open episode with its outcome, writes its `/episode`
    /// record and flushes the chunk to the file, so the episode survives a
    /// crash of the recorder. Returns the record written.
    pub fn end_episode(&mut self, success: bool) -> Result<EpisodeRecord, DemoError> {
        let Some(open) = self.episode.take() else {
            return Err(self.sequence_error("end_episode", "outside an episode".to_string()));
        };
        let record = EpisodeRecord {
            index: open.index,
            split: open.split,
            seed: open.seed,
            length: open.steps,
            success,
        };
        let log_time = open.start_ns + u64::from(open.steps) * STEP_PERIOD_NS;
        self.write_json(self.channels.episode, open.index, log_time, &record)?;
        self.mcap.flush().map_err(|source| DemoError::Write {
            path: self.path.clone(),
            source,
        })?;
        self.written_indices.insert(open.index);
        self.next_start_ns = log_time + EPISODE_GAP_NS;
        Ok(record)
    }

    /// Writes the summary and footer and closes the file. An episode still
    /// open is left without its record (readers skip it) and reported as an
    /// error after the file has been completed.
    pub fn finish(mut self) -> Result<(), DemoError> {
        let path = self.path.clone();
        self.mcap.finish().map_err(|source| DemoError::Write {
            path: path.clone(),
            source,
        })?;
        let open = self.episode.take();
        let file = self
            .mcap
            .into_inner()
            .into_inner()
            .map_err(|error| DemoError::Io {
                path: path.clone(),
                source: error.into_error(),
            })?;
        file.sync_all().map_err(|source| DemoError::Io {
            path: path.clone(),
            source,
        })?;
        match open {
            Some(open) => Err(DemoError::Sequence {
                path,
                call: "finish",
                state: format!(
                    "while episode {} was open ({} steps not kept)",
                    open.index, open.steps
                ),
            }),
            None => Ok(()),
        }
    }

    fn sequence_error(&self, call: &'static str, state: String) -> DemoError {
        DemoError::Sequence {
            path: self.path.clone(),
            call,
            state,
        }
    }

    fn check_length(
        &self,
        field: &'static str,
        expected: usize,
        got: usize,
    ) -> Result<(), DemoError> {
        if expected == got {
            Ok(())
        } else {
            Err(DemoError::LengthMismatch {
                path: self.path.clone(),
                field,
                expected,
                got,
            })
        }
    }

    fn write_json(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
        value: &impl Serialize,
    ) -> Result<(), DemoError> {
        self.message.clear();
        // Writing JSON into a Vec fails only for maps with non-string keys,
        // which none of these messages have.
        serde_json::to_writer(&mut self.message, value)
            .expect("serialising a demos message into memory cannot fail");
        self.write_message(channel_id, sequence, log_time)
    }

    fn write_message(
        &mut self,
        channel_id: u16,
        sequence: u32,
        log_time: u64,
    ) -> Result<(), DemoError> {
        let header = MessageHeader {
            channel_id,
            sequence,
            log_time,
            publish_time: log_time,
        };
        self.mcap
            .write_to_known_channel(&header, &self.message)
            .map_err(|source| DemoError::Write {
                path: self.path.clone(),
                source,
            })
    }
}
