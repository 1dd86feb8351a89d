//! `gordon.v1.FrameResult`, written by hand so its `version` and `model_hash` are shared
//! [`Bytes`]: every result carries them, and cloning a `Bytes` is a reference count where
//! a `String` would be a heap allocation per result. A proto `string` and `bytes` field
//! have the same wire encoding, so clients see exactly `reward.proto`'s message (the test
//! below checks it against a message with `String` fields).
use bytes::Bytes;

use crate::proto::FrameError;

#[derive(Clone, PartialEq, prost::Message)]
pub struct FrameResult {
    /// r = -s * distance + beta * goal
    #[prost(float, tag = "1")]
    pub reward: f32,
    /// Embedding distance to the goal embedding (unscaled).
    #[prost(float, tag = "2")]
    pub distance: f32,
    #[prost(float, tag = "3")]
    pub goal_prob: f32,
    #[prost(bool, tag = "4")]
    pub goal: bool,
    #[prost(uint32, tag = "5")]
    pub subtask: u32,
    #[prost(bool, tag = "6")]
    pub subtask_done: bool,
    #[prost(bool, tag = "7")]
    pub task_done: bool,
    /// Model version that scored this frame (UTF-8).
    #[prost(bytes = "bytes", tag = "8")]
    pub version: Bytes,
    /// Bundle hash (hex, UTF-8).
    #[prost(bytes = "bytes", tag = "9")]
    pub model_hash: Bytes,
    /// Set when the frame was refused; the other fields are then zero.
    #[prost(message, optional, tag = "10")]
    pub error: Option<FrameError>,
    #[prost(uint32, tag = "11")]
    pub goal_streak: u32,
}

impl FrameResult {
    pub fn version_str(&self) -> &str {
        std::str::from_utf8(&self.version).unwrap_or("")
    }

    pub fn model_hash_str(&self) -> &str {
        std::str::from_utf8(&self.model_hash).unwrap_or("")
    }
}

#[cfg(test)]
mod tests {
    use prost::Message;

    use super::*;

    /// What prost generates for reward.proto's FrameResult (strings).
    #[derive(Clone, PartialEq, prost::Message)]
    struct Generated {
        #[prost(float, tag = "1")]
        reward: f32,
        #[prost(float, tag = "2")]
        distance: f32,
        #[prost(float, tag = "3")]
        goal_prob: f32,
        #[prost(bool, tag = "4")]
        goal: bool,
        #[prost(uint32, tag = "5")]
        subtask: u32,
        #[prost(bool, tag = "6")]
        subtask_done: bool,
        #[prost(bool, tag = "7")]
        task_done: bool,
        #[prost(string, tag = "8")]
        version: String,
        #[prost(string, tag = "9")]
        model_hash: String,
        #[prost(message, optional, tag = "10")]
        error: Option<FrameError>,
        #[prost(uint32, tag = "11")]
        goal_streak: u32,
    }

    #[test]
    fn wire_identical_to_the_string_message() {
        let ours = FrameResult {
            reward: -0.5,
            distance: 1.25,
            goal_prob: 0.75,
            goal: true,
            subtask: 2,
            subtask_done: true,
            task_done: false,
            version: Bytes::from_static(b"12"),
            model_hash: Bytes::from_static(b"abcdef"),
            error: Some(FrameError {
                field: "objects[1].center[0]".into(),
                reason: "not finite".into(),
            }),
            goal_streak: 3,
        };
        let theirs = Generated::decode(ours.encode_to_vec().as_slice()).unwrap();
        assert_eq!(
            (
                theirs.version.as_str(),
                theirs.model_hash.as_str(),
                theirs.subtask,
                theirs.goal_streak
            ),
            ("12", "abcdef", 2, 3)
        );
        assert_eq!(theirs.encode_to_vec(), ours.encode_to_vec());
        assert_eq!(
            FrameResult::decode(theirs.encode_to_vec().as_slice()).unwrap(),
            ours
        );
    }
}
