//! safeauto-drive: where the database, the driving pipeline and the MLN meet.
//!
//! - [`rules`]: the shipped MLN rule sets (compiled once per process) and `/verify`'s types;
//! - [`verifier`]: the MLN as the pipeline's `ActionVerifier`, and `/verify` (with the combined view);
//! - [`retrieve`]: the [`Retriever`] seam between the pipeline and a collection;
//! - [`drive`]: a drive's request, options and `/prompt` answer;
//! - [`family`]: the datasets (BDD-X, DriveLM) behind one trait, and the one dispatch on a
//!   collection's family: prepare (retrieve), prompt and drive one situation;
//! - [`eval`]: drive labelled situations and score them;
//! - [`mllm`]: which MLLM answers;
//! - [`policy`]: what training the learned policy on a collection reports, saving and loading it;
//! - [`policy_job`]: that training as a service job, and the policies a server keeps loaded.

pub mod drive;
pub mod error;
pub mod eval;
pub mod family;
pub mod mllm;
pub mod policy;
pub mod policy_job;
pub mod retrieve;
pub mod rules;
pub mod verifier;

pub use drive::{DriveOptions, DriveRequest, PromptResponse};
pub use error::DriveServiceError;
pub use eval::{
    eval_drive, eval_drivelm, DriveLmPeer, EvalDriveLmReport, EvalDriveReport, LabelledDriveLm,
    LabelledSituation, Labels,
};
pub use family::{
    policy_networks, prepare, prepare_as, train_policy, with_family, Bddx, DatasetFamily, DriveLm,
    FamilyVisitor, Outcome, Preparation, Prepared,
};
pub use mllm::{build_mllm, openai_config, MllmChoice};
pub use policy::{
    load_policy, PolicyTrainError, PolicyTrainProgress, PolicyTrainReport, PolicyTrainSummary,
};
pub use policy_job::{start_policy_job, PolicyCache, PolicyTrainRequest};
pub use retrieve::{CollectionRetriever, ExperienceReader, Retriever, Situation};
pub use rules::{Family, RuleSet, VerifyRequest, VerifyResponse, VerifyServiceError};
pub use verifier::MlnVerifier;
