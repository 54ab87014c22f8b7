//! SafeAuto's downstream stages (paper Figure 1) as plain library code: the retrieval-augmented
//! prompt, MLLM clients (and a learned CPU policy that answers like one), action-text parsing, MLN
//! post-verification with re-prompt, evaluators and the PDCE loss. The crate knows nothing of the store or the MLN engine: retrieved experiences
//! arrive as [`view::ExperienceView`]s and verification goes through [`verify::ActionVerifier`].

pub mod dataset;
pub mod drive;
pub mod eval;
pub mod format;
pub mod mllm;
pub mod parser;
pub mod pdce;
pub mod policy;
pub mod prompt;
pub mod verify;
pub mod view;

pub use drive::{DriveConfig, DriveError, DriveErrorKind, DriveOutcome, Stage, Trace};
pub use mllm::{Mllm, MllmError, MllmRequest, OpenAiClient, OpenAiConfig, RetrievalPolicy};
pub use policy::{
    DriveLmPolicy, LearnedPolicy, PolicyConfig, PolicyExample, Prediction, TrainedPolicy,
};
pub use prompt::{Conversation, Role, Turn};
pub use verify::{
    ActionProbabilities, ActionVerifier, CombineConfig, Combined, Verification, VerifyError,
    WorldProbability,
};
pub use view::{DriveLmExperienceView, DriveLmQueryView, ExperienceView, QueryView, ViewError};
