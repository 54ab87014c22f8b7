//! The answer of a drive of any family.

use safeauto_pipeline::drive::DriveLmOutcome;
use safeauto_pipeline::DriveOutcome;
use serde::Serialize;

/// The answer of a drive of any family, serialised as the family's own.
#[derive(Debug, Clone, Serialize)]
#[serde(untagged)]
pub enum Outcome {
    Bddx(DriveOutcome),
    DriveLm(DriveLmOutcome),
}

impl From<DriveOutcome> for Outcome {
    fn from(o: DriveOutcome) -> Self {
        Outcome::Bddx(o)
    }
}

impl From<DriveLmOutcome> for Outcome {
    fn from(o: DriveLmOutcome) -> Self {
        Outcome::DriveLm(o)
    }
}
